"""The router network every slot shares (``policies/slot_policy.py``, issue 31): its layers by hand,
permutation equivariance, what empty slots change (nothing), checkpoints, training flags and play."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hydra_env import Alignment
from hydra_env.data import DatasetConfig
from policies.learned_router import (
    DEFAULT_CHECKPOINT,
    MLP_POLICY,
    SLOT_SHARED_POLICY,
    GuardRouter,
    LearnedRouter,
    RouterCard,
    RouterCheckpointError,
    build_policy,
    load_checkpoint,
    policy_class,
    save_checkpoint,
)
from policies.slot_policy import SlotSharedPolicy
from policies.train_router import TrainRouterArgs, initial_weights, parse_args, train_router

SLOTS, ROUTES = 3, 3


def _policy(net_arch: tuple[int, ...] = (8, 8), features: str = "basic", seed: int = 0) -> SlotSharedPolicy:
    torch.manual_seed(seed)
    policy = build_policy(SLOTS, net_arch, ROUTES, False, features, SLOT_SHARED_POLICY)
    with torch.no_grad():  # SB3 starts the heads near zero (gain 0.01); spread them so outputs differ
        for p in policy.parameters():
            p.uniform_(-0.7, 0.7)
    return policy


def _obs(policy: SlotSharedPolicy, present: list[int], seed: int = 0) -> dict[str, np.ndarray]:
    space = policy.observation_space
    space.seed(seed)
    obs = {k: np.asarray(v.sample()) for k, v in space.spaces.items()}
    obs["present"] = np.asarray(present, dtype=np.int8)
    obs["slots"][obs["present"] == 0] = 0.0
    return obs


def _outputs(policy: SlotSharedPolicy, obs: dict[str, np.ndarray]) -> tuple[list[np.ndarray], float]:
    tensor, _ = policy.obs_to_tensor(obs)
    with torch.no_grad():
        dist = policy.get_distribution(tensor).distribution
        value = float(policy.predict_values(tensor))
    return [d.probs[0].numpy() for d in dist], value


def _permuted(obs: dict[str, np.ndarray], order: list[int]) -> dict[str, np.ndarray]:
    out = {**obs, "slots": obs["slots"][order], "present": obs["present"][order]}
    mask = obs["action_mask"].copy()
    for i, j in enumerate(order):
        mask[i * ROUTES:(i + 1) * ROUTES] = obs["action_mask"][j * ROUTES:(j + 1) * ROUTES]
    out["action_mask"] = mask
    return out


def test_layers_by_hand() -> None:
    """One hidden layer: ``h_k = tanh(W [x_k, mean_occupied x] + b)``, routes ``R h_k + r``, the
    alignment ``A mean_occupied h + a``, the value from the critic's own layer the same way."""
    policy = _policy(net_arch=(5,))
    obs = _obs(policy, [1, 0, 1], seed=3)
    rows = np.concatenate([obs["slots"], obs["present"][:, None],
                           obs["action_mask"][:SLOTS * ROUTES].reshape(SLOTS, ROUTES),
                           np.broadcast_to(np.r_[obs["ego"], obs["action_mask"][SLOTS * ROUTES:]],
                                           (SLOTS, len(obs["ego"]) + len(Alignment)))], axis=1).astype(np.float64)
    state = {k: v.double().numpy() for k, v in policy.state_dict().items()}

    def layer(prefix: str) -> tuple[np.ndarray, np.ndarray]:
        pooled = rows[[0, 2]].mean(axis=0)  # slot 1 is empty: left out of the mean
        x = np.concatenate([rows, np.broadcast_to(pooled, rows.shape)], axis=1)
        h = np.tanh(x @ state[f"{prefix}.layers.0.weight"].T + state[f"{prefix}.layers.0.bias"])
        return h, h[[0, 2]].mean(axis=0)

    h, pooled = layer("mlp_extractor.policy_net")
    routes = h @ state["action_net.route.weight"].T + state["action_net.route.bias"]
    alignment = pooled @ state["action_net.alignment.weight"].T + state["action_net.alignment.bias"]
    _, critic = layer("mlp_extractor.value_net")
    value = critic @ state["value_net.weight"].T + state["value_net.bias"]

    def softmax(z: np.ndarray) -> np.ndarray:
        e = np.exp(z - z.max())
        return e / e.sum()

    probs, got_value = _outputs(policy, obs)
    for k in range(SLOTS):
        np.testing.assert_allclose(probs[k], softmax(routes[k]), rtol=1e-5)
    np.testing.assert_allclose(probs[SLOTS], softmax(alignment), rtol=1e-5)
    assert got_value == pytest.approx(float(value[0]), rel=1e-5)


@pytest.mark.parametrize("order", [[1, 0, 2], [2, 0, 1], [2, 1, 0]])
def test_permuting_slots_permutes_their_routes(order: list[int]) -> None:
    policy = _policy(features="guard")
    obs = _obs(policy, [1, 1, 1], seed=1)
    probs, value = _outputs(policy, obs)
    moved, moved_value = _outputs(policy, _permuted(obs, order))
    for i, j in enumerate(order):
        np.testing.assert_allclose(moved[i], probs[j], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(moved[SLOTS], probs[SLOTS], rtol=1e-5, atol=1e-7)
    assert moved_value == pytest.approx(value, rel=1e-5)
    # the MLP router is not equivariant: each slot position has weights of its own
    torch.manual_seed(0)
    mlp = build_policy(SLOTS, (8, 8), ROUTES, False, "guard")
    with torch.no_grad():
        for p in mlp.parameters():
            p.uniform_(-0.7, 0.7)
    flat, _ = _outputs(mlp, obs)
    flat_moved, _ = _outputs(mlp, _permuted(obs, order))
    assert not all(np.allclose(flat_moved[i], flat[j], atol=1e-4) for i, j in enumerate(order))


def test_an_empty_slot_changes_no_occupied_slot() -> None:
    policy = _policy()
    obs = _obs(policy, [1, 0, 1], seed=2)
    probs, value = _outputs(policy, obs)
    other = {**obs, "slots": obs["slots"].copy()}
    other["slots"][1] = 0.9  # whatever an empty slot's row holds, the pooled mean leaves it out
    moved, moved_value = _outputs(policy, other)
    for k in (0, 2):
        np.testing.assert_allclose(moved[k], probs[k], rtol=1e-6)
    assert moved_value == pytest.approx(value, rel=1e-6)
    # no slot occupied: the mean runs over every row, so the value still reads the ego's columns
    empty = _obs(policy, [0, 0, 0], seed=2)
    _, v1 = _outputs(policy, empty)
    _, v2 = _outputs(policy, {**empty, "ego": 1.0 - empty["ego"]})
    assert v1 != pytest.approx(v2)


def test_spaces_and_kinds_are_checked() -> None:
    from gymnasium import spaces

    policy = _policy()
    with pytest.raises(ValueError, match=r"MultiDiscrete\(\[3, 3, 3, 3\]\) for 3 slots of 3 routes"):
        SlotSharedPolicy(policy.observation_space, spaces.MultiDiscrete([3, 3, 3]), lambda _: 0.0, net_arch=[8])
    with pytest.raises(ValueError, match="actor's and the critic's layers must be alike"):
        SlotSharedPolicy(policy.observation_space, policy.action_space, lambda _: 0.0,
                         net_arch={"pi": [8], "vf": [16]})
    with pytest.raises(ValueError, match=r"router policy must be one of \['mlp', 'slot_shared'\]; got 'gnn'"):
        policy_class("gnn")
    with pytest.raises(ValueError, match="policy must be one of"):
        RouterCard.new(3, (8,), False, {}, {}, policy="gnn")


def test_checkpoint_records_the_network_and_loads_it_back(tmp_path: Path) -> None:
    policy = _policy(features="guard")
    card = RouterCard.new(SLOTS, (8, 8), False, {"command": "test"}, {}, features="guard", policy=SLOT_SHARED_POLICY)
    _, meta = save_checkpoint(policy, card, tmp_path / "r")
    assert json.loads(meta.read_text())["policy"] == "slot_shared"
    loaded, back = load_checkpoint(tmp_path / "r")
    assert isinstance(loaded, SlotSharedPolicy) and back.policy == SLOT_SHARED_POLICY
    obs = _obs(policy, [1, 1, 0])
    for a, b in zip(_outputs(policy, obs)[0], _outputs(loaded, obs)[0]):
        np.testing.assert_array_equal(a, b)
    # an MLP's card names no network: the shipped routers' cards (and their digests) are as before
    assert "policy" not in json.loads(DEFAULT_CHECKPOINT.with_suffix(".json").read_text())
    assert load_checkpoint(DEFAULT_CHECKPOINT)[1].policy == MLP_POLICY
    # weights of one network under a card naming the other are refused, naming the network
    mlp = build_policy(SLOTS, (8, 8), ROUTES, False, "guard")
    save_checkpoint(mlp, card, tmp_path / "wrong")
    with pytest.raises(RouterCheckpointError, match=r"does not fit a 3-slot router \(slot_shared\) with net_arch \[8, 8\]"):
        load_checkpoint(tmp_path / "wrong")
    raw = json.loads(meta.read_text())
    for bad in ("gnn", 7):
        meta.write_text(json.dumps({**raw, "policy": bad}))
        with pytest.raises(RouterCheckpointError, match="'policy' must be"):
            load_checkpoint(tmp_path / "r")


def test_guard_router_plays_a_slot_shared_checkpoint(tmp_path: Path) -> None:
    import hydra_env

    policy = _policy(features="guard")
    card = RouterCard.new(SLOTS, (8, 8), False, {"command": "test"}, {}, features="guard", policy=SLOT_SHARED_POLICY)
    save_checkpoint(policy, card, tmp_path / "g")
    router = GuardRouter(tmp_path / "g")
    env = hydra_env.parallel_env("attack", dataset=DatasetConfig(seed=9102, num_sequences=1, num_frames=3,
                                                                 domains=("d0", "d1", "d2")),
                                 observe_ray_evidence=True)
    obs, infos = env.reset(seed=0)
    router.reset(env)
    actions = router.act(obs, infos)
    view = LearnedRouter(tmp_path / "g")
    view.reset(env)
    probs, _ = _outputs(policy, view.observe(obs))
    slot = {a: i for i, a in enumerate(router.assigner.state.occupants) if a is not None}
    assert set(slot) == set(env.agents) - {"ego"}
    for agent, i in slot.items():
        assert actions[agent] == int(np.argmax(probs[i]))
        assert router.explain()["suspicion"][agent] == pytest.approx(float(probs[i][0]))


def test_train_router_trains_resumes_and_fine_tunes_a_slot_shared_router(tmp_path: Path) -> None:
    args = parse_args(["--policy", "slot_shared", "--slots", "3", "--net-arch", "8"])
    assert args.policy == SLOT_SHARED_POLICY
    with pytest.raises(SystemExit):
        parse_args(["--policy", "gnn"])
    tiny = TrainRouterArgs(preset="latent", slots=3, num_sequences=1, num_frames=4, held_out=(), pose_noises=(0.0,),
                           n_envs=1, subproc=False, n_steps=32, batch_size=32, n_epochs=2, net_arch=(8,),
                           progress=False, total_steps=32, policy=SLOT_SHARED_POLICY, log=str(tmp_path / "logs"),
                           out=str(tmp_path / "r"), save_every=32)
    model, summary = train_router(tiny)
    assert isinstance(model.policy, SlotSharedPolicy) and summary["steps"] == 32
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    resumed, summary = train_router(dataclasses.replace(tiny, total_steps=64, resume=True))
    assert isinstance(resumed.policy, SlotSharedPolicy) and summary["steps"] == 64 and summary["resumed_from_step"] == 32
    assert any(not torch.equal(before[k], v) for k, v in resumed.policy.state_dict().items())
    card = RouterCard.new(3, (8,), False, {"command": "test"}, summary, policy=SLOT_SHARED_POLICY)
    save_checkpoint(model.policy, card, tmp_path / "start")
    start = dataclasses.replace(tiny, init_from=str(tmp_path / "start"))
    fresh = build_policy(3, (8,), policy=SLOT_SHARED_POLICY)
    initial_weights(fresh, start)
    for name, tensor in model.policy.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[name], tensor, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"policy 'slot_shared' \(this run: 'mlp'\)"):
        initial_weights(build_policy(3, (8,)), dataclasses.replace(start, policy=MLP_POLICY))
