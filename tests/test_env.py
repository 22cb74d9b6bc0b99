"""The PettingZoo environment: API contract, spaces, determinism, validation, churn, rendering."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from conftest import digest

import hydra_env
from hydra_env.config import PRESETS
from hydra_env.data import DatasetConfig

SMALL = DatasetConfig(seed=3, num_sequences=2, num_frames=8, domains=("d0", "d1", "d2"))


def make(preset: str = "latent", **kwargs):  # noqa: ANN201
    kwargs.setdefault("dataset", SMALL)
    return hydra_env.parallel_env(preset, **kwargs)


def random_actions(env, obs, rng: np.random.Generator, ego=(0, 0)) -> dict:  # noqa: ANN001
    return {a: np.array(ego) if a == "ego" else int(rng.choice(np.flatnonzero(obs[a]["action_mask"])))
            for a in env.agents}


ONE_SEQUENCE = DatasetConfig(seed=3, num_sequences=1, num_frames=5, domains=("d0", "d1", "d2"))
"""For the API test of the fixed-collaborator presets: its two episodes (it stops each at the end) need
no second sequence, and the second replays the message cache; churn keeps SMALL's arrivals and departures."""


@pytest.mark.parametrize("preset", PRESETS)
def test_parallel_api_test_passes(preset: str) -> None:
    extra = {} if preset == "churn" else {"dataset": ONE_SEQUENCE}
    if preset == "attack":  # a spoofer whose map PGD takes one step (the API, not the attack, is tested here)
        from hydra_env.config import Attack

        extra["attack"] = Attack("spoof", iterations=1)
    env = make(preset, pose_noise=0.2, max_agents=40, **extra)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="No agents present but not all possible_agents")  # pool > used
        parallel_api_test(env, num_cycles=200)


@pytest.mark.parametrize(("preset", "kinds", "archs"), [
    ("latent", ["H_P", "X_P", "X_P"], [0, 0, 0]),
    ("arch", ["H_P", "X_S", "X_V"], [0, 1, 2]),
])
def test_paper_presets_give_three_collaborators_of_the_paper_kinds(preset, kinds, archs) -> None:
    env = make(preset)
    obs, infos = env.reset(seed=0)
    assert env.agents == ["ego", "cav_000", "cav_001", "cav_002"]
    assert [infos[a]["truth"]["kind"] for a in env.agents[1:]] == kinds
    assert [int(obs[a]["architecture"]) for a in env.agents[1:]] == archs
    assert obs["ego"]["num_collaborators"] == 3
    for a in env.agents:
        assert "kind" not in obs[a] and "truth" not in obs[a]  # privileged, infos only
    # the presets' collaborators stay the whole episode
    rng = np.random.default_rng(0)
    for _ in range(SMALL.num_frames - 1):
        obs, rew, term, trunc, infos = env.step(random_actions(env, obs, rng))
        assert not any(term.values()) and env.agents == ["ego", "cav_000", "cav_001", "cav_002"]
    obs, rew, term, trunc, infos = env.step(random_actions(env, obs, rng))
    assert all(trunc.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_observations_lie_in_their_spaces_and_spaces_are_cached() -> None:
    env = make("churn", pose_noise=0.3, observe_features=True, max_boxes=16)
    obs, _ = env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(6):
        for a in env.agents:
            assert env.observation_space(a) is env.observation_space(a)
            assert env.action_space(a) is env.action_space(a)
            assert env.observation_space(a).contains(obs[a]), a
        if a != "ego":
            assert obs[a]["features"].shape == (64, 120, 120)
        obs, *_ = env.step(random_actions(env, obs, rng))
        if not env.agents:
            break
    with pytest.raises(KeyError, match="unknown agent 'bob'"):
        env.observation_space("bob")


def test_reward_and_infos_carry_the_step_ap_table() -> None:
    env = make("latent")
    obs, _ = env.reset(seed=2)
    acts = {a: np.array([0, 0]) if a == "ego" else 1 for a in env.agents}
    obs, rew, term, trunc, infos = env.step(acts)
    info = infos["ego"]
    assert set(info["ap"]) == {"0.3", "0.5", "0.7"}
    assert set(info["ap"]["0.5"]) == {"vehicle", "pedestrian", "truck", "total"}
    assert rew["ego"] == pytest.approx(info["ap"]["0.5"]["total"]) and len(set(rew.values())) == 1
    assert info["routes"] == {"cav_000": "LATE", "cav_001": "LATE", "cav_002": "LATE"}
    assert "timings_ms" not in info  # wall-clock: on env.last_timings, so seeded infos are identical
    assert {"stage1", "stage2", "score", "step_total"} <= set(env.last_timings)
    env.last_timings.clear()  # a fresh dict each call
    assert env.last_timings and env.last_timings == dict(env.last.timings_ms)
    assert env.accumulator.num_frames == 1
    assert env.accumulator.ap(0.5) == pytest.approx(rew["ego"])


def test_zero_pose_noise_reports_true_poses_and_noise_moves_them() -> None:
    env = make("latent", pose_noise=0.0)
    obs, infos = env.reset(seed=3)
    for a in env.agents[1:]:
        np.testing.assert_allclose(obs[a]["pose"], infos[a]["truth"]["true_pose"], atol=1e-4)
    env = make("latent", pose_noise=2.0)
    obs, infos = env.reset(seed=3)
    offsets = [np.hypot(*(obs[a]["pose"][:2] - infos[a]["truth"]["true_pose"][:2])) for a in env.agents[1:]]
    assert max(offsets) > 0.2


def rollout(seed: int, preset: str = "churn", steps: int = 12) -> list[str]:
    """Digests of ``steps`` random steps: 12 cross the end of SMALL's 8-frame episode and an unseeded reset."""
    env = make(preset, pose_noise=0.3)
    obs, infos = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [digest(env.agents, obs, infos)]
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            trace.append(digest("reset", env.agents, obs, infos))
        out = env.step(random_actions(env, obs, rng))
        obs, infos = out[0], out[4]
        trace.append(digest(env.agents, *out))
    return trace


def test_same_seed_same_trajectory_other_seed_other_trajectory() -> None:
    a, b = rollout(7), rollout(7)
    assert a == b
    assert rollout(8) != a


def test_a_rejected_step_leaves_the_env_exactly_as_it_was() -> None:
    env, ref = make("latent", pose_noise=0.2), make("latent", pose_noise=0.2)
    obs, _ = env.reset(seed=4)
    ref.reset(seed=4)
    good = {"ego": np.array([0, 0]), "cav_000": 2, "cav_001": 1, "cav_002": 0}
    bad = [
        ({k: v for k, v in good.items() if k != "cav_001"}, ValueError, r"missing actions for live agents \['cav_001'\]"),
        ({**good, "cav_007": 1}, ValueError, r"not live: \['cav_007'\]"),
        ({**good, "zed": 1}, ValueError, r"not live: \['zed'\]"),
        ({**good, "cav_000": 3}, ValueError, r"agent 'cav_000': action 3 out of range"),
        ({**good, "cav_002": -1}, ValueError, r"agent 'cav_002': action -1 out of range"),
        ({**good, "cav_000": 1.0}, ValueError, r"agent 'cav_000': action must be an integer .* got 1.0"),
        ({**good, "cav_000": True}, ValueError, r"agent 'cav_000': action must be an integer .* got True"),
        ({**good, "ego": [0]}, ValueError, r"agent 'ego': action must be 2 integers"),
        ({**good, "ego": [0.0, 0.0]}, ValueError, r"agent 'ego': action must be 2 integers"),
        ({**good, "ego": [3, 0]}, ValueError, r"agent 'ego': alignment 3 out of range"),
        ({**good, "ego": [0, 2]}, ValueError, r"agent 'ego': smoothing 2"),
        ([("ego", 0)], ValueError, r"actions must be a dict"),
    ]
    for actions, error, match in bad:
        with pytest.raises(error, match=match):
            env.step(actions)
    assert env.accumulator.num_frames == 0 and env.frame_index == ref.frame_index
    assert env._rng.bit_generator.state == ref._rng.bit_generator.state  # no draw was made
    out, out_ref = env.step(good), ref.step(good)
    assert digest(*out) == digest(*out_ref)


def test_actions_accept_numpy_scalars_and_arrays() -> None:
    env = make("latent")
    env.reset(seed=5)
    acts = {"ego": (0, 0), "cav_000": np.int64(2), "cav_001": np.array(1), "cav_002": np.array([0])}
    env.step(acts)
    assert env.last.routes == {"cav_000": 2, "cav_001": 1, "cav_002": 0}


def test_routing_changes_what_is_fused() -> None:
    env = make("latent")
    obs, _ = env.reset(seed=6)
    drop = {a: np.array([0, 0]) if a == "ego" else 0 for a in env.agents}
    env.step(drop)
    alone = env.last
    env.reset(seed=6)
    late = {a: np.array([0, 0]) if a == "ego" else 1 for a in env.agents}
    env.step(late)
    assert len(env.last.final) >= len(alone.final)  # late boxes only add (NMS keeps the best of overlaps)
    assert len(env.last.stage1) == len(alone.stage1)  # stage 1 is the ego alone in both


def test_render_rgb_array() -> None:
    env = make("latent", render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    first = env.render()
    env.step({a: np.array([0, 0]) if a == "ego" else 2 for a in env.agents})
    image = env.render()
    assert image.shape == (640, 640, 3) and image.dtype == np.uint8
    assert first.shape == image.shape and not np.array_equal(first, image)
    green = (image[..., 1] > 120) & (image[..., 0] < 90) & (image[..., 2] < 90)
    assert green.sum() > 50  # ground-truth boxes drawn
    assert make("latent").render() is None
    with pytest.raises(ValueError, match="render_mode"):
        make("latent", render_mode="ascii")


@pytest.mark.parametrize("steps", [pytest.param(120, id="120-steps"),
                                   pytest.param(1000, id="1000-steps", marks=pytest.mark.slow)])
def test_churn_stress_every_id_once_per_episode(steps: int) -> None:
    """Random routes through many churn episodes: no id comes back within an episode, arrivals earn
    nothing on their first step. The default run plays 120 steps (at least 6 episodes, both sequences;
    250 took about 70 s on 2 cores, the single slowest test); ``-m slow`` the full 1000."""
    env = make("churn", pose_noise=0.2, cache_entries=20000, max_agents=64,
               dataset=DatasetConfig(seed=5, num_sequences=2, num_frames=20, domains=("d0", "d1", "d2")))
    obs, infos = env.reset(seed=11)
    rng = np.random.default_rng(11)
    joins = leaves = episodes = 0
    seen, finished = set(env.agents), set()
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            episodes += 1
            seen, finished = set(env.agents), set()
        before = set(env.agents)
        obs, rew, term, trunc, infos = env.step(random_actions(env, obs, rng))
        left = {a for a, t in term.items() if t}
        assert left <= before and not left & set(env.agents)
        arrived = set(env.agents) - before
        assert not arrived & seen, "an id came back within an episode"
        assert all(rew[a] == 0.0 for a in arrived)
        seen |= arrived
        finished |= left
        joins += len(arrived)
        leaves += len(left)
    assert episodes >= steps // 25 and joins > steps // 10 and leaves > steps // 10


def episode_ap(route_of_kind: dict[str, int], iou: float = 0.5, frames: int = 10, noise: float = 0.0,
               ego_action: tuple[int, int] = (0, 0)) -> float:
    """Total AP over the same frames (two sequences of the latent preset) under a truth-based routing."""
    from hydra_env.metrics import DetectionAccumulator

    env = make("latent", pose_noise=noise,
               dataset=DatasetConfig(seed=21, num_sequences=2, num_frames=frames, domains=("d0", "d1", "d2")))
    acc = DetectionAccumulator()
    for sequence in range(2):
        obs, infos = env.reset(seed=sequence, options={"sequence": sequence})
        kinds = {a: infos[a]["truth"]["kind"] for a in env.agents[1:]}
        assert sorted(kinds.values()) == ["H_P", "X_P", "X_P"]
        while env.agents:
            env.step({a: np.array(ego_action) if a == "ego" else route_of_kind[kinds[a]] for a in env.agents})
            acc.add_frame(env.last.final.boxes, env.last.final.scores, env.last.final.labels, env.last.gt.boxes,
                          env.last.gt.labels)
    return acc.ap(iou)


@pytest.mark.slow  # 13-66 s on 2 cores (the default run stays near its budget): pytest -m slow
def test_fusing_latent_heterogeneous_features_contaminates() -> None:
    """The paper's contamination effect exists in our world: fusing X_P features (what a metadata-blind
    system does, since their architecture matches) scores below fusing only H_P and late-fusing X_P."""
    blind = episode_ap({"H_P": 2, "X_P": 2})
    oracle = episode_ap({"H_P": 2, "X_P": 1})
    assert blind < oracle - 0.02, (blind, oracle)


ORACLE = {"H_P": 2, "X_P": 1}


@pytest.mark.slow  # 13-66 s on 2 cores (the default run stays near its budget): pytest -m slow
def test_ag_pgo_and_smoothing_raise_ap_under_pose_noise() -> None:
    """Latent preset, sigma 0.4 (iid), H_P INTERMEDIATE and X_P LATE: AG-PGO raises total AP@0.7 over
    no alignment, and with smoothing on top it still does (CoAlign's own tests are in
    tests/test_alignment.py; it is no longer played here, where it was only printed). (Since
    AG-PGO also corrects the INTERMEDIATE agent, smoothing no longer adds to it on this episode:
    0.417 vs 0.426; the filter treats each frame's iid report as evidence, see docs/results.md.)"""
    frames = 20
    none = episode_ap(ORACLE, 0.7, frames, noise=0.4, ego_action=(0, 0))
    agpgo = episode_ap(ORACLE, 0.7, frames, noise=0.4, ego_action=(2, 0))
    smoothed = episode_ap(ORACLE, 0.7, frames, noise=0.4, ego_action=(2, 1))
    print(f"AP@0.7 none {none:.4f}  ag_pgo {agpgo:.4f}  ag_pgo+smoothing {smoothed:.4f}")
    assert agpgo > none + 0.005, (none, agpgo)
    assert smoothed > none + 0.005, (none, smoothed)


def test_alignment_reports_iterations_and_moves_late_poses_towards_truth() -> None:
    env = make("latent", pose_noise=0.6)
    obs, infos = env.reset(seed=9)
    kinds = {a: infos[a]["truth"]["kind"] for a in env.agents[1:]}
    err_reported, err_used = [], []
    while env.agents:
        _, _, _, _, infos = env.step({a: np.array([2, 0]) if a == "ego" else ORACLE[kinds[a]] for a in env.agents})
        last = env.last
        assert infos["ego"]["alignment"] == "AG_PGO" and "ag_pgo" in infos["ego"]["alignment_iterations"]
        for a, route in last.routes.items():
            if route.name == "LATE":
                err_reported.append(np.hypot(*(last.reported[a][:2] - last.true[a][:2])))
                err_used.append(np.hypot(*(last.used[a][:2] - last.true[a][:2])))
    assert np.mean(err_used) < 0.5 * np.mean(err_reported), (np.mean(err_reported), np.mean(err_used))
