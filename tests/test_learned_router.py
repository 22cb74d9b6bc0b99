"""The PPO router: a short training beats a random router; checkpoints; LearnedRouter on the plain env."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import hydra_env
from hydra_env.data import DatasetConfig
from hydra_env.env.central import CentralRouterEnv
from policies.learned_router import DEFAULT_CHECKPOINT, LearnedRouter, RouterCard, load_checkpoint, save_checkpoint
from policies.train_router import TrainRouterArgs, _env_config, evaluate_router, main, train_router

TINY_ARGS = dict(preset="latent", slots=3, num_sequences=1, num_frames=4, held_out=(), pose_noises=(0.0,), n_envs=1,
                 subproc=False, n_steps=128, batch_size=64, progress=False)


def _train(out: Path, total_steps: int, **kw):  # noqa: ANN003, ANN202
    args = TrainRouterArgs(**{**TINY_ARGS, **kw}, total_steps=total_steps, log=str(out / "logs"),
                           out=str(out / "router"))
    model, summary = train_router(args)
    card = RouterCard.new(args.slots, tuple(args.net_arch), False, {"command": "test"}, summary)
    save_checkpoint(model.policy, card, args.out)
    return model, summary, args


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """1024 PPO steps on a 4-frame latent world (seeded), and the checkpoint it saves: what beating a
    random router needs (about 2 minutes on 2 cores, so only the slow test below asks for it)."""
    return _train(tmp_path_factory.mktemp("router"), 1024)


@pytest.fixture(scope="module")
def briefly_trained(tmp_path_factory: pytest.TempPathFactory):  # noqa: ANN201
    """One PPO rollout and update (64 steps) on the same world, and its checkpoint: the tests of the
    checkpoint's plumbing (the plain env's view, the bench, load errors) need trained weights, not a
    router that is any good, and 1024 steps cost them about 15x as much."""
    return _train(tmp_path_factory.mktemp("router_brief"), 64, n_steps=64)


def _tiny_env(args: TrainRouterArgs) -> CentralRouterEnv:
    return CentralRouterEnv(slots=args.slots, config=_env_config(args, 0.0))


@pytest.mark.slow  # 13-66 s on 2 cores (the default run stays near its budget): pytest -m slow
def test_ppo_router_beats_a_random_router(trained) -> None:  # noqa: ANN001
    model, summary, args = trained
    assert summary["steps"] >= 1024
    env = _tiny_env(args)
    env.action_space.seed(0)
    random_reward = evaluate_router(lambda _: env.action_space.sample(), env, 4, 100)
    ppo_reward = evaluate_router(lambda o: model.predict(o, deterministic=True)[0], env, 4, 100)
    # random routes drop or contaminate often; measured here 0.64 (random) vs 0.88 (PPO)
    assert ppo_reward > random_reward + 0.1, (random_reward, ppo_reward)
    assert (Path(args.log) / "progress.csv").is_file()


def test_learned_router_on_the_plain_env_matches_the_gym_view(briefly_trained) -> None:  # noqa: ANN001
    model, summary, args = briefly_trained
    assert summary["steps"] >= 64
    env = _tiny_env(args)
    obs, _ = env.reset(seed=5)
    view_routes, done = [], False
    while not done:
        obs, _, _, done, info = env.step(model.predict(obs, deterministic=True)[0])
        view_routes.append((info["routes"], info["alignment"]))
    router = LearnedRouter.load(args.out)
    plain = hydra_env.parallel_env(config=_env_config(args, 0.0))
    obs, infos = plain.reset(seed=5)
    router.reset(plain)
    plain_routes = []
    while plain.agents:
        obs, _, _, _, infos = plain.step(router.act(obs, infos))
        plain_routes.append((infos["ego"]["routes"], infos["ego"]["alignment"]))
    assert plain_routes == view_routes
    assert router.explain()["routes"] == plain_routes[-1][0]


def test_learned_router_runs_in_the_bench(briefly_trained) -> None:  # noqa: ANN001
    from hydra_env.bench.policy_strings import parse_policy
    from hydra_env.bench.runner import Job, run_job

    _, _, args = briefly_trained
    spec = parse_policy(f"policies.learned_router:LearnedRouter(path={args.out!r})")
    [result] = run_job(Job("churn", 0.4, 0, 4, (spec,)))
    assert len(result.steps) == 4 and all(0.0 <= s.reward <= 1.0 for s in result.steps)
    assert all(set(s.routes.values()) <= {"DROP", "LATE", "INTERMEDIATE"} for s in result.steps)


def test_checkpoint_errors_are_clear(tmp_path: Path, briefly_trained) -> None:  # noqa: ANN001
    _, _, args = briefly_trained
    with pytest.raises(FileNotFoundError, match="router checkpoint file .*nothing.safetensors not found"):
        load_checkpoint(tmp_path / "nothing")
    meta = json.loads(Path(args.out + ".json").read_text())
    stale = tmp_path / "stale"
    Path(str(stale) + ".safetensors").write_bytes(Path(args.out + ".safetensors").read_bytes())
    Path(str(stale) + ".json").write_text(json.dumps({**meta, "slot_features": ["active", "something_old"]}))
    with pytest.raises(ValueError, match="trained on features .*retrain"):
        load_checkpoint(stale)
    wrong = tmp_path / "wrong"
    Path(str(wrong) + ".safetensors").write_bytes(Path(args.out + ".safetensors").read_bytes())
    Path(str(wrong) + ".json").write_text(json.dumps({**meta, "slots": 5}))
    with pytest.raises(ValueError, match="does not fit a 5-slot router"):
        load_checkpoint(wrong)


def test_shipped_checkpoint_loads_and_records_its_training() -> None:
    router = LearnedRouter.load()
    card = router.card
    assert card.slots >= 2 and card.training["command"].startswith("python -m policies.train_router")
    assert "pp-d2-s2" in card.training["held_out"]
    size = Path(str(DEFAULT_CHECKPOINT) + ".safetensors").stat().st_size
    assert size < 5 * 2**20
    env = hydra_env.parallel_env("latent", dataset=DatasetConfig(seed=1, num_sequences=1, num_frames=2,
                                                                 domains=("d0", "d1", "d2")))
    obs, infos = env.reset(seed=0)
    router.reset(env)
    actions = router.act(obs, infos)
    assert set(actions) == set(env.agents) and actions["ego"].shape == (2,)


def test_train_router_cli_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "r"
    argv = ["--preset", "latent", "--slots", "2", "--num-sequences", "1", "--num-frames", "3", "--held-out",
            "--pose-noises", "0.0", "--n-envs", "1", "--no-subproc", "--total-steps", "64", "--n-steps", "32",
            "--batch-size", "32", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    router = LearnedRouter.load(out)
    assert router.slots == 2 and router.card.training["total_steps"] == 64 and router.card.training["held_out"] == []
    assert router.card.results["steps"] >= 64
    assert np.isfinite(router.card.results["minutes"])
