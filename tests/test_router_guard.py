"""The router's lie-evidence view and training with attackers (issue 31, item 2): the ``"guard"``
columns by hand, the view and its env check, ``with_attackers``' shares, the training flags."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hydra_env.collab.occupancy import ray_evidence
from hydra_env.config import Attack, make_config, with_attackers
from hydra_env.core.detections import Detections
from hydra_env.data import DatasetConfig
from hydra_env.env.central import CentralRouterEnv
from hydra_env.env.router_features import (
    FEATURE_SETS,
    FREE_SPACE_SCALE,
    GUARD_FEATURES,
    POSE_SHIFT_SCALE_M,
    POSE_TURN_SCALE_DEG,
    RELATIVE_FEATURES,
    SLOT_FEATURES,
    RouterObservation,
    guard_features,
    relative_features,
)
from hydra_env.env.slots import SlotAssigner
from hydra_env.env.spaces import pack_detections
from hydra_env.env.suspicion import pose_correction
from hydra_env.geometry.transforms import se2_inverse, transform_boxes
from policies.train_router import _env_config, parse_args

TINY = DatasetConfig(seed=9102, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))


def _dets(boxes: np.ndarray) -> Detections:
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return Detections(b, np.full(len(b), 0.9), np.zeros(len(b), dtype=np.int64))


def _collab(own: np.ndarray, pose: np.ndarray) -> dict:
    return {**pack_detections("detections", _dets(own), 16), **pack_detections("local_detections", _dets(own), 16),
            "pose": np.asarray(pose, dtype=np.float32), "architecture": 0, "action_mask": np.ones(3, dtype=np.int8)}


def _ego(boxes: np.ndarray, evidence: tuple[np.ndarray, np.ndarray]) -> dict:
    return {**pack_detections("detections", _dets(boxes), 16), "ray_passes": evidence[0], "ray_hits": evidence[1]}


def test_guard_features_by_hand() -> None:
    # The ego's one ray (sensor 2 m up, ground point 10 m ahead) crosses body height over x in [3, 8.5]:
    # 8 samples in the 4 cells of a 2 m x 0.5 m box at (4, 0.25), density 2 per cell, nothing hit
    # (test_defenses works the ray through). A collaborator at the ego's origin claims that box.
    evidence = ray_evidence(np.array([[10.0, 0.0, 0.0]]), 2.0, cell=0.5, extent=48.0)
    claimed = np.array([[4.0, 0.25, 0.8, 2.0, 0.5, 1.6, 0.0]])
    f = dict(zip(GUARD_FEATURES, guard_features(_collab(claimed, np.zeros(3)), _ego(claimed[:0], evidence))))
    assert f["free_space"] == pytest.approx(2.0 / FREE_SPACE_SCALE)
    assert f["pose_shift"] == 0.0 and f["pose_turn"] == 0.0  # nothing of the ego's to align to
    # A pose liar: eight boxes both see, reported 2 m, 2 m and 5 degrees off.
    rng = np.random.default_rng(0)
    world = np.array([[x, y, 0.8, 4.0, 2.0, 1.6, 0.0] for x, y in rng.uniform(-30, 30, (8, 2))])
    truth = np.array([5.0, -3.0, 0.2])
    own = transform_boxes(world, se2_inverse(truth))
    lied = truth + np.array([2.0, 2.0, np.deg2rad(5.0)])
    ego = _ego(world, (np.zeros((192, 192), np.int32), np.zeros((192, 192), np.int32)))
    shift, turn = pose_correction(_collab(own, lied), ego)
    f = dict(zip(GUARD_FEATURES, guard_features(_collab(own, lied), ego)))
    assert f["free_space"] == 0.0  # no ray passed anywhere
    assert f["pose_shift"] == pytest.approx(min(shift / POSE_SHIFT_SCALE_M, 1.0), abs=1e-6)
    assert f["pose_turn"] == pytest.approx(turn / POSE_TURN_SCALE_DEG, abs=1e-6) and f["pose_turn"] > 0.7
    honest = dict(zip(GUARD_FEATURES, guard_features(_collab(own, truth), ego)))
    assert honest["pose_shift"] < 0.02 and honest["pose_turn"] < 0.02


def test_the_guard_view_extends_the_relative_one_and_needs_ray_evidence() -> None:
    relative = RouterObservation(slots=2, max_boxes=16, comm_range=100.0, features="relative")
    guard = RouterObservation(slots=2, max_boxes=16, comm_range=100.0, features="guard")
    assert guard.slot_columns == (*SLOT_FEATURES, *RELATIVE_FEATURES, *GUARD_FEATURES) == FEATURE_SETS["guard"]
    evidence = ray_evidence(np.array([[10.0, 0.0, 0.0]]), 2.0, cell=0.5, extent=48.0)
    claimed = np.array([[4.0, 0.25, 0.8, 2.0, 0.5, 1.6, 0.0], [20.0, 3.0, 0.8, 4.0, 2.0, 1.6, 0.0]])
    ego = _ego(claimed[1:], evidence)
    collab = {"cav_000": _collab(claimed, np.zeros(3))}
    a = relative.build(ego, collab, SlotAssigner(2).update(["cav_000"]))
    b = guard.build(ego, collab, SlotAssigner(2).update(["cav_000"]))
    assert guard.space().contains(b)
    n = len(SLOT_FEATURES) + len(RELATIVE_FEATURES)
    np.testing.assert_array_equal(b["slots"][:, :n], a["slots"])
    np.testing.assert_array_equal(b["slots"][0, n:], guard_features(collab["cav_000"], ego))
    np.testing.assert_array_equal(b["slots"][0, len(SLOT_FEATURES):n], relative_features(collab["cav_000"], ego))
    assert b["slots"][0, n] > 0 and not b["slots"][1].any()
    with pytest.raises(ValueError, match="features='guard' reads the ego's ray evidence"):
        CentralRouterEnv(preset="latent", slots=3, features="guard", dataset=TINY)


def test_central_router_env_with_the_guard_view_sees_the_pose_liar() -> None:
    env = CentralRouterEnv(preset="attack", slots=3, features="guard", dataset=TINY, observe_ray_evidence=True,
                           attack="pose")
    o, info = env.reset(seed=1)
    shift = len(SLOT_FEATURES) + len(RELATIVE_FEATURES) + GUARD_FEATURES.index("pose_shift")
    seen = []
    for _ in range(2):
        assert env.observation_space.contains(o)
        seen.append(o["slots"][:, shift].copy())
        o, _, _, _, info = env.step(np.array([1, 1, 1, 2]))
    liar = [i for i, a in enumerate(env.parallel.state_slots.occupants) if a is not None
            and env.base.churn.live[a].attack is not None]
    assert len(liar) == 1
    honest = [i for i in range(3) if i != liar[0]]
    for frame in seen:  # the liar's 2.8 m / 5 degree lie stands out of the honest agents' corrections
        assert frame[liar[0]] > 0.7 > 0.4 > frame[honest].max()


def test_with_attackers_puts_the_share_of_liars_into_the_mix() -> None:
    churn = make_config("churn").churn
    mixed = with_attackers(churn, ("spoof", Attack("pose", pose_offset=(1.0, 0.0, 0.0))), 0.25)
    liars = [s for s in mixed.mix if s.attack is not None]
    assert mixed.mix[:len(churn.mix)] == churn.mix and len(liars) == 2 * len(churn.mix)
    total = sum(s.weight for s in mixed.mix)
    assert sum(s.weight for s in liars) / total == pytest.approx(0.25)
    spoof = [s for s in liars if s.attack.kind == "spoof"]
    assert sum(s.weight for s in spoof) / total == pytest.approx(0.125)
    assert {s.model for s in spoof} == {s.model for s in churn.mix}
    assert all(s.attack is None for s in mixed.initial)
    for bad, match in (((), "attacks"), (("lie",), "attacks"), (("spoof",), "share")):
        with pytest.raises(ValueError, match=match):
            with_attackers(churn, bad, 1.0 if match == "share" else 0.2)
    with pytest.raises(ValueError, match="non-empty mix"):
        with_attackers(make_config("latent").churn, ("spoof",), 0.2)


def test_train_router_takes_attacks_into_the_training_mix() -> None:
    args = parse_args(["--features", "guard", "--attacks", "spoof", "pose", "--attack-share", "0.3", "--no-attack-map"])
    assert args.attacks == ("spoof", "pose") and args.attack_share == 0.3 and not args.attack_map
    cfg = _env_config(args, 0.4)
    assert cfg.observe_ray_evidence
    liars = [s for s in cfg.churn.mix if s.attack is not None]
    assert {s.attack.kind for s in liars} == {"spoof", "pose"} and not any(s.attack.feature_attack for s in liars)
    assert "pp-d2-s2" not in {s.model for s in cfg.churn.mix}  # the held-out kind stays out, liar or not
    plain = _env_config(parse_args([]), 0.4)
    assert not plain.observe_ray_evidence and all(s.attack is None for s in plain.churn.mix)
    assert dataclasses.replace(cfg, churn=plain.churn, observe_ray_evidence=False) == plain
    with pytest.raises(ValueError, match="kind"):
        _env_config(parse_args(["--attacks", "lie"]), 0.0)


def test_guard_router_scores_its_drop_probability(tmp_path) -> None:  # noqa: ANN001
    import hydra_env
    from policies.learned_router import GuardRouter, RouterCard, build_policy, save_checkpoint

    policy = build_policy(3, (8,), features="guard")
    save_checkpoint(policy, RouterCard.new(3, (8,), False, {"command": "test"}, {}, features="guard"), tmp_path / "g")
    router = GuardRouter(tmp_path / "g")
    with pytest.raises(ValueError, match="features='guard' reads the ego's ray evidence"):
        router.reset(hydra_env.parallel_env("attack", dataset=TINY))
    env = hydra_env.parallel_env("attack", dataset=TINY, observe_ray_evidence=True)
    obs, infos = env.reset(seed=0)
    router.reset(env)
    actions = router.act(obs, infos)
    suspicion = router.explain()["suspicion"]
    assert set(suspicion) == set(env.agents) - {"ego"} and all(0.0 < v < 1.0 for v in suspicion.values())
    import torch

    twin = GuardRouter(tmp_path / "g")  # a fresh router sees the frame as the first did
    twin.reset(env)
    view = twin.observe(obs)
    with torch.no_grad():
        dist = router.policy.get_distribution(router.policy.obs_to_tensor(view)[0]).distribution
    slot = {a: i for i, a in enumerate(router.assigner.state.occupants) if a is not None}
    for agent, p in suspicion.items():
        assert p == pytest.approx(float(dist[slot[agent]].probs[0, 0]))
        assert actions[agent] == int(dist[slot[agent]].probs[0].argmax())  # deterministic: the mode


def _liar_slot(env: CentralRouterEnv) -> tuple[int, list[int]]:
    occupants = env.parallel.state_slots.occupants
    liars = [i for i, a in enumerate(occupants) if a is not None and env.base.churn.live[a].attack is not None]
    honest = [i for i, a in enumerate(occupants) if a is not None and i not in liars]
    assert len(liars) == 1 and len(honest) == 2
    return liars[0], honest


def test_misjudge_cost_prices_each_misjudged_collaborator() -> None:
    kwargs = {"preset": "attack", "slots": 3, "dataset": dataclasses.replace(TINY, num_frames=5), "attack": "pose"}
    priced, plain = CentralRouterEnv(misjudge_cost=0.25, **kwargs), CentralRouterEnv(**kwargs)
    priced.reset(seed=3), plain.reset(seed=3)
    liar, honest = _liar_slot(priced)
    assert _liar_slot(plain) == (liar, honest)  # same seed, same join order
    late = np.array([1, 1, 1, 2])
    keep_all = late.copy()
    drop_liar = late.copy()
    drop_liar[liar] = 0
    drop_honest = drop_liar.copy()
    drop_honest[honest[0]] = 0
    drop_wrong = late.copy()
    drop_wrong[honest] = 0
    for action, wrong in ((keep_all, 1), (drop_liar, 0), (drop_wrong, 3)):  # the liar kept, two honest dropped
        _, r, _, _, info = priced.step(action)
        _, r0, _, _, info0 = plain.step(action)
        assert info["misjudged"] == wrong and "misjudged" not in info0
        assert r == pytest.approx(r0 - 0.25 * wrong, abs=1e-12) and info["ap"] == info0["ap"]
    _, r, _, _, info = priced.step(drop_honest)
    assert info["misjudged"] == 1  # the liar dropped, one honest agent dropped
    for bad in (-0.1, float("nan"), float("inf"), True, "0.1"):
        with pytest.raises(ValueError, match="misjudge_cost must be a finite number >= 0"):
            CentralRouterEnv(misjudge_cost=bad, **kwargs)


def test_misjudge_cost_counts_honest_drops_where_no_one_lies() -> None:
    env = CentralRouterEnv(preset="latent", slots=3, dataset=TINY, misjudge_cost=1.0)
    env.reset(seed=0)
    live = sum(a is not None for a in env.parallel.state_slots.occupants)
    _, _, _, _, info = env.step(np.array([0, 0, 0, 2]))
    assert info["misjudged"] == live == 3
    _, _, _, _, info = env.step(np.array([1, 2, 1, 2]))
    assert info["misjudged"] == 0


def test_train_router_fine_tunes_from_a_checkpoint(tmp_path) -> None:  # noqa: ANN001
    import torch

    from policies.learned_router import RouterCard, build_policy, save_checkpoint
    from policies.train_router import initial_weights, training_env_signature

    args = parse_args(["--features", "guard", "--attacks", "spoof", "--misjudge-cost", "0.1", "--slots", "3",
                       "--net-arch", "8", "--init-from", str(tmp_path / "start")])
    assert args.misjudge_cost == 0.1 and args.init_from == str(tmp_path / "start")
    start = build_policy(3, (8,), features="guard")
    with torch.no_grad():
        for p in start.parameters():
            p.uniform_(-0.5, 0.5)
    save_checkpoint(start, RouterCard.new(3, (8,), False, {"command": "test"}, {}, training_env_signature(args),
                                          "guard"), tmp_path / "start")
    fresh = build_policy(3, (8,), features="guard")
    initial_weights(fresh, args)
    for name, tensor in start.state_dict().items():
        torch.testing.assert_close(fresh.state_dict()[name], tensor, rtol=0, atol=0)
    other = dataclasses.replace(args, slots=4)
    with pytest.raises(ValueError, match=r"does not fit this run: slots 3 \(this run: 4\)"):
        initial_weights(build_policy(4, (8,), features="guard"), other)
    with pytest.raises(ValueError, match=r"features 'guard' \(this run: 'relative'\)"):
        initial_weights(fresh, dataclasses.replace(args, features="relative"))


def test_with_attackers_can_make_only_some_kinds_lie() -> None:
    churn = make_config("churn").churn
    mixed = with_attackers(churn, ("spoof", "pose"), 0.3, models=("pp-d0-s0", "pp-d0-s7"))
    liars = [s for s in mixed.mix if s.attack is not None]
    assert {s.model for s in liars} == {"pp-d0-s0", "pp-d0-s7"} and len(liars) == 4
    total = sum(s.weight for s in mixed.mix)
    assert sum(s.weight for s in liars) / total == pytest.approx(0.3)
    assert all(s.weight / total == pytest.approx(0.075) for s in liars)  # 0.3 over 2 kinds x 2 attacks
    for bad in ((), ("pp-d9-s9",), ["pp-d0-s0"]):
        with pytest.raises(ValueError, match="models"):
            with_attackers(churn, ("spoof",), 0.3, models=bad)
    args = parse_args(["--features", "guard", "--attacks", "spoof", "--liar-models", "pp-d0-s7"])
    cfg = _env_config(args, 0.0)
    assert {s.model for s in cfg.churn.mix if s.attack is not None} == {"pp-d0-s7"}
    with pytest.raises(ValueError, match="liar_models needs attacks"):
        _env_config(parse_args(["--liar-models", "pp-d0-s7"]), 0.0)


def test_train_router_refuses_to_fine_tune_from_another_env() -> None:
    from policies.learned_router import COMM_CHECKPOINT, RouterEnvMismatch, build_policy
    from policies.train_router import initial_weights

    args = parse_args(["--init-from", str(COMM_CHECKPOINT)])  # router-comm: 7 codec routes; this run: 3, no link
    with pytest.raises(RouterEnvMismatch, match="routes 7 \\(env: 3\\)"):
        initial_weights(build_policy(4, (64, 64)), args)


def test_guard_router_drops_at_its_threshold(tmp_path) -> None:  # noqa: ANN001
    """``drop_threshold=t``: DROP exactly where P(DROP) >= t, else the most likely other route, but LATE
    where DROP was the most likely one (a suspect's map is never fused)."""
    import torch

    import hydra_env
    from hydra_env import Route
    from policies.learned_router import GuardRouter, RouterCard, build_policy, save_checkpoint

    torch.manual_seed(3)
    policy = build_policy(3, (8,), features="guard")
    with torch.no_grad():
        for p in policy.parameters():
            p.uniform_(-1.0, 1.0)
    save_checkpoint(policy, RouterCard.new(3, (8,), False, {"command": "test"}, {}, features="guard"), tmp_path / "g")
    env = hydra_env.parallel_env("attack", dataset=TINY, observe_ray_evidence=True)
    obs, infos = env.reset(seed=0)
    plain = GuardRouter(tmp_path / "g")
    plain.reset(env)
    mode = plain.act(obs, infos)
    suspicion = plain.explain()["suspicion"]
    assert len(set(suspicion.values())) == 3
    twin = GuardRouter(tmp_path / "g")  # a fresh router's view of the frame: what each act below sees
    twin.reset(env)
    with torch.no_grad():
        dist = policy.get_distribution(policy.obs_to_tensor(twin.observe(obs))[0]).distribution
    slot = {a: i for i, a in enumerate(twin.assigner.state.occupants) if a is not None}
    for t in sorted(suspicion.values()):  # each agent's own P(DROP) as the threshold: it and those above DROP
        router = GuardRouter(tmp_path / "g", drop_threshold=t)
        router.reset(env)
        actions = router.act(obs, infos)
        assert router.explain()["suspicion"] == suspicion
        for agent, p in suspicion.items():
            probs = dist[slot[agent]].probs[0].numpy()
            other = max((r for r in range(len(probs)) if r != int(Route.DROP)), key=lambda r: probs[r])
            if int(probs.argmax()) == int(Route.DROP):
                other = int(Route.LATE)
            assert actions[agent] == (int(Route.DROP) if p >= t else other)
        assert np.array_equal(actions["ego"], mode["ego"])  # the alignment stays the policy's
    assert sum(v == int(Route.DROP) for k, v in actions.items() if k != "ego") >= 1
    # By hand: every slot's route logits DROP 1.0, LATE 0.0, INTERMEDIATE 0.5 -> P 0.506, 0.186, 0.307.
    # Under t = 0.6 the suspect goes LATE, not to its second most likely route (its map is not fused).
    with torch.no_grad():
        head = policy.action_net
        head.weight.zero_()
        head.bias.zero_()
        head.bias[:3 * 3] = torch.tensor([1.0, 0.0, 0.5]).repeat(3)
    save_checkpoint(policy, RouterCard.new(3, (8,), False, {"command": "test"}, {}, features="guard"), tmp_path / "s")
    for t, want in ((0.6, int(Route.LATE)), (0.5, int(Route.DROP))):
        router = GuardRouter(tmp_path / "s", drop_threshold=t)
        router.reset(env)
        got = router.act(obs, infos)
        assert all(v == want for k, v in got.items() if k != "ego"), (t, got)
        assert all(abs(p - 0.5064) < 1e-3 for p in router.explain()["suspicion"].values())
    for bad in (0.0, 1.5, True, "0.3", float("nan")):
        with pytest.raises(ValueError, match="GuardRouter: drop_threshold must be a finite number in"):
            GuardRouter(tmp_path / "g", drop_threshold=bad)
    with pytest.raises(ValueError, match="cannot be combined with deterministic=False"):
        GuardRouter(tmp_path / "g", deterministic=False, drop_threshold=0.3)
