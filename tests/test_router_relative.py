"""The opt-in ego-relative router features (issue 30): values by hand, properties, the view, cards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydra_env.core.detections import Detections
from hydra_env.data import DatasetConfig
from hydra_env.env.central import CentralRouterEnv
from hydra_env.env.router_features import (
    FEATURE_SETS,
    OFFSET_SCALE_M,
    RELATIVE_FEATURES,
    RELATIVE_GATE_M,
    SLOT_FEATURES,
    RouterObservation,
    relative_features,
)
from hydra_env.env.slots import SlotAssigner
from hydra_env.env.spaces import pack_detections
from hydra_env.geometry.transforms import se2_inverse, transform_boxes
from policies.learned_router import (
    LearnedRouter,
    RouterCard,
    RouterCheckpointError,
    build_policy,
    load_checkpoint,
    save_checkpoint,
)
from policies.train_router import parse_args

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))
SIZE = [4.0, 2.0, 1.5]


def _dets(centres: list[tuple[float, float]], scores: list[float]) -> Detections:
    boxes = np.array([[x, y, 0.0, *SIZE, 0.0] for x, y in centres]).reshape(-1, 7)
    return Detections(boxes, np.array(scores, dtype=np.float64), np.zeros(len(scores), dtype=np.int64))


def _collab(own: Detections, pose: tuple[float, float, float], k: int = 10) -> dict:
    return {**pack_detections("detections", own, k), **pack_detections("local_detections", own, k),
            "pose": np.array(pose, dtype=np.float32), "architecture": 0, "action_mask": np.ones(3, dtype=np.int8)}


def _named(values: np.ndarray) -> dict[str, float]:
    return dict(zip(RELATIVE_FEATURES, map(float, values)))


def test_relative_features_by_hand() -> None:
    # The agent sits at (10, 0) facing +y (yaw pi/2): its (0, 5) is the ego's (5, 0), its (2, 0) the
    # ego's (10, 2), its (0, -30) the ego's (40, 0), which the ego does not see.
    own = _dets([(0.0, 5.0), (2.0, 0.0), (0.0, -30.0)], [0.9, 0.6, 0.3])
    ego = pack_detections("detections", _dets([(5.3, 0.4), (10.1, 2.0), (-20.0, 0.0)], [0.8, 0.7, 0.4]), 10)
    f = _named(relative_features(_collab(own, (10.0, 0.0, np.pi / 2)), ego))
    # offsets placed - ego: (-0.3, -0.4) and (-0.1, 0.0); mean (-0.2, -0.2), each 0.2236 m from it
    expected = {"view_overlap": 2 / 3, "novel_fraction": 1 / 3, "novel_mean_score": 0.3,
                "pose_offset": np.hypot(0.2, 0.2) / OFFSET_SCALE_M, "offset_spread": np.hypot(0.1, 0.2) / OFFSET_SCALE_M}
    assert f.keys() == expected.keys()
    for key, value in expected.items():
        assert f[key] == pytest.approx(value, abs=1e-5), key


def test_offsets_use_confident_pairs_only_and_the_gate_holds() -> None:
    own = _dets([(0.0, 0.0), (20.0, 0.0), (40.0, 0.0)], [0.9, 0.45, 0.9])
    # the first pair is 0.5 m apart (confident), the second 0.5 m with a 0.45 box (not confident),
    # the third just beyond the gate: unmatched, so novel
    ego = pack_detections("detections", _dets([(0.0, 0.5), (20.0, -0.5), (40.0 + RELATIVE_GATE_M + 0.1, 0.0)],
                                              [0.9, 0.9, 0.9]), 10)
    f = _named(relative_features(_collab(own, (0.0, 0.0, 0.0)), ego))
    assert f["view_overlap"] == pytest.approx(2 / 3) and f["novel_fraction"] == pytest.approx(1 / 3)
    assert f["novel_mean_score"] == pytest.approx(0.9)
    assert f["pose_offset"] == pytest.approx(0.5 / OFFSET_SCALE_M, abs=1e-6) and f["offset_spread"] == 0.0


def test_relative_features_without_boxes() -> None:
    none = _dets([], [])
    ego = pack_detections("detections", _dets([(1.0, 1.0)], [0.9]), 10)
    assert not relative_features(_collab(none, (0.0, 0.0, 0.0)), ego).any()
    f = _named(relative_features(_collab(_dets([(3.0, 0.0), (9.0, 0.0)], [0.6, 0.2]), (0.0, 0.0, 0.0)),
                                 pack_detections("detections", none, 10)))
    assert f == pytest.approx({"view_overlap": 0.0, "novel_fraction": 1.0, "novel_mean_score": 0.4,
                               "pose_offset": 0.0, "offset_spread": 0.0})


@settings(max_examples=40, deadline=None)
@given(st.floats(-1.4, 1.4), st.floats(-1.4, 1.4), st.floats(-np.pi, np.pi), st.floats(-40.0, 40.0),
       st.floats(-40.0, 40.0), st.integers(1, 6))
def test_a_reported_translation_error_is_the_pose_offset(dx: float, dy: float, yaw: float, px: float, py: float,
                                                         n: int) -> None:
    """Ego boxes at the true places, the agent's pose reported off by (dx, dy): every box matches and
    the offset is the error itself (within the gate), whatever the agent's true pose."""
    if np.hypot(dx, dy) >= RELATIVE_GATE_M:
        return
    true = np.array([px, py, yaw])
    world = _dets([(15.0 * i - 30.0, 7.0 * (i % 2)) for i in range(n)], [0.9] * n)  # 15 m apart in the ego frame
    own_boxes = transform_boxes(world.boxes, se2_inverse(true))  # the same boxes in the agent's frame
    own = Detections(own_boxes, world.scores, world.labels)
    reported = (px + dx, py + dy, yaw)
    f = _named(relative_features(_collab(own, reported), pack_detections("detections", world, 10)))
    assert f["view_overlap"] == pytest.approx(1.0) and f["novel_fraction"] == 0.0
    assert f["pose_offset"] == pytest.approx(np.hypot(dx, dy) / OFFSET_SCALE_M, abs=2e-5)  # float32 poses
    assert f["offset_spread"] == pytest.approx(0.0, abs=2e-5)


def test_the_relative_view_extends_the_basic_one() -> None:
    basic = RouterObservation(slots=2, max_boxes=10, comm_range=100.0)
    relative = RouterObservation(slots=2, max_boxes=10, comm_range=100.0, features="relative")
    assert relative.slot_columns == (*SLOT_FEATURES, *RELATIVE_FEATURES) == FEATURE_SETS["relative"]
    own = _dets([(0.0, 5.0), (2.0, 0.0)], [0.9, 0.6])
    ego = pack_detections("detections", _dets([(5.3, 0.4)], [0.8]), 10)
    collab = {"cav_000": _collab(own, (10.0, 0.0, np.pi / 2))}
    a = basic.build(ego, collab, SlotAssigner(2).update(["cav_000"]))
    b = relative.build(ego, collab, SlotAssigner(2).update(["cav_000"]))
    assert relative.space().contains(b) and b["slots"].shape == (2, len(SLOT_FEATURES) + len(RELATIVE_FEATURES))
    np.testing.assert_array_equal(b["slots"][:, :len(SLOT_FEATURES)], a["slots"])
    np.testing.assert_array_equal(b["slots"][0, len(SLOT_FEATURES):], relative_features(collab["cav_000"], ego))
    assert not b["slots"][1].any()
    for key in ("present", "ego", "action_mask"):
        np.testing.assert_array_equal(a[key], b[key])
    with pytest.raises(ValueError, match="features must be one of \\['basic', 'guard', 'relative'\\]; got 'ego'"):
        RouterObservation(slots=2, max_boxes=10, comm_range=100.0, features="ego")


def test_central_router_env_with_relative_features() -> None:
    with pytest.raises(ValueError, match="CentralRouterEnv: features must be one of"):
        CentralRouterEnv(preset="latent", slots=3, features="all", dataset=TINY)
    env = CentralRouterEnv(preset="latent", slots=3, pose_noise=0.4, features="relative", dataset=TINY)
    plain = CentralRouterEnv(preset="latent", slots=3, pose_noise=0.4, dataset=TINY)
    assert env.observation_space["slots"].shape == (3, len(FEATURE_SETS["relative"]))
    o, _ = env.reset(seed=5)
    p, _ = plain.reset(seed=5)
    for _ in range(2):
        assert env.observation_space.contains(o)
        np.testing.assert_array_equal(o["slots"][:, :len(SLOT_FEATURES)], p["slots"])
        live = o["present"].astype(bool)
        assert o["slots"][live, len(SLOT_FEATURES) + RELATIVE_FEATURES.index("view_overlap")].max() > 0.0
        action = np.array([2, 1, 1, 2])
        o, r, _, _, _ = env.step(action)
        p, q, _, _, _ = plain.step(action)
        assert r == q  # the view does not change the env


def test_relative_router_checkpoint_round_trip(tmp_path: Path) -> None:
    policy = build_policy(3, (8,), features="relative")
    card = RouterCard.new(3, (8,), False, {"command": "test"}, {}, features="relative")
    save_checkpoint(policy, card, tmp_path / "r")
    loaded, got = load_checkpoint(tmp_path / "r")
    assert got.features == "relative" and got.slot_features == FEATURE_SETS["relative"]
    router = LearnedRouter(tmp_path / "r")
    import hydra_env

    env = hydra_env.parallel_env("latent", dataset=TINY)
    obs, infos = env.reset(seed=0)
    router.reset(env)
    assert router.view is not None and router.view.features == "relative"
    actions = router.act(obs, infos)
    assert set(actions) == set(env.agents)
    meta = json.loads((tmp_path / "r.json").read_text())
    assert meta["slot_features"] == list(FEATURE_SETS["relative"])
    # a basic card's weights do not fit a relative card: refused naming the file
    save_checkpoint(build_policy(3, (8,)), card, tmp_path / "mixed")
    with pytest.raises(RouterCheckpointError, match="mixed.safetensors"):
        load_checkpoint(tmp_path / "mixed")


def test_train_router_takes_the_feature_set() -> None:
    assert parse_args(["--features", "relative"]).features == "relative"
    assert parse_args([]).features == "basic"
    with pytest.raises(SystemExit):
        parse_args(["--features", "everything"])
