"""Lying collaborators (issue 31, item 1): the attacks' formulas by hand, their effect on hand-checked
scenes of a small world, truth only in the infos, determinism, and honest configs unchanged."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import hydra_env
from conftest import digest
from hydra_env.collab.attacks import GHOST_SCORE, GHOST_SIZE, ghost_box, with_ghost, without_near
from hydra_env.config import Attack, AgentSpec, ChurnConfig
from hydra_env.core.detections import Detections
from hydra_env.data import DatasetConfig
from hydra_env.env.attacks import ActiveAttack, draw_attack, pose_lie, replayed_index
from hydra_env.geometry.transforms import se2_relative, transform_boxes, wrap_angle
from hydra_env.perception import zoo
from hydra_env.perception.adversarial import head_targets, local_loss, pgd

WORLD = DatasetConfig(seed=9100, num_sequences=1, num_frames=4, domains=("d0", "d1", "d2"))
ATTACKER = "cav_000"


def _env(attack: Attack | None, model: str = "pp-d0-s0", **kw):  # noqa: ANN202
    churn = ChurnConfig(initial=(AgentSpec(model, attack=attack), AgentSpec("pp-d1-s1")), leave_out_of_range=False,
                        **kw)
    return hydra_env.parallel_env("latent", dataset=WORLD, churn=churn, max_boxes=64)


def _boxes(obs: dict, name: str) -> np.ndarray:
    return np.asarray(obs[name], dtype=np.float64)[obs[f"{name}_mask"].astype(bool)]


# -- formulas by hand ---------------------------------------------------------------------------
def test_attack_config_is_validated() -> None:
    for bad in ({"kind": "jam"}, {"kind": "spoof", "eps": 0.0}, {"kind": "spoof", "iterations": True},
                {"kind": "replay", "lag": 0}, {"kind": "spoof", "ghost_distance": (30.0, 5.0)},
                {"kind": "pose", "pose_offset": (1.0, 2.0)}, {"kind": "remove", "remove_radius": -1.0}):
        field = [k for k in bad if k != "kind"] or ["kind"]
        with pytest.raises(ValueError, match=f"Attack.{field[0]}"):
            Attack(**bad)
    with pytest.raises(ValueError, match="AgentSpec.attack"):
        AgentSpec("pp-d0-s0", attack="spoof")  # type: ignore[arg-type]
    assert Attack("spoof").attacks_map and not Attack("spoof", feature_attack=False).attacks_map
    assert Attack("perturb").attacks_map and not Attack("pose").attacks_map


def test_ghost_box_is_ahead_of_the_ego_by_hand() -> None:
    # The ego at (10, 0) in the sender's frame, heading +y: 5 m ahead of it is (10, 5), heading +y.
    box = ghost_box(np.array([10.0, 0.0, np.pi / 2]), 5.0, 0.8)
    np.testing.assert_allclose(box, [10.0, 5.0, 0.8, *GHOST_SIZE, np.pi / 2], atol=1e-12)
    dets = with_ghost(Detections.empty(), box)
    assert len(dets) == 1 and dets.scores[0] == GHOST_SCORE and dets.labels[0] == 0


def test_without_near_removes_within_the_radius() -> None:
    boxes = np.zeros((3, 7))
    boxes[:, 0] = [1.0, 3.0, 3.0001]
    boxes[:, 3:6] = 1.0
    kept, removed = without_near(Detections(boxes, np.ones(3), np.zeros(3, dtype=np.int64)), np.array([0.0, 0.0]), 3.0)
    assert removed.tolist() == [True, True, False] and kept.boxes[:, 0].tolist() == [3.0001]


def test_pose_lie_and_replay_rules() -> None:
    lie = pose_lie(ActiveAttack(Attack("pose", pose_offset=(1.0, -2.0, 90.0)), "d0"))
    np.testing.assert_allclose(lie, [1.0, -2.0, np.pi / 2])
    assert pose_lie(None) is None and pose_lie(ActiveAttack(Attack("spoof"), "d0")) is None
    replay = ActiveAttack(Attack("replay", lag=3), "d0")
    assert [replayed_index(replay, t, 2) for t in (2, 4, 5, 9)] == [2, 2, 2, 6]
    assert replayed_index(None, 7, 0) == 7
    rng = np.random.default_rng(0)
    d = draw_attack(Attack("spoof", ghost_distance=(5.0, 30.0)), "d0", rng).ghost_distance
    assert 5.0 <= d <= 30.0 and d == np.random.default_rng(0).uniform(5.0, 30.0)


def test_pgd_moves_the_head_loss_the_way_it_is_told() -> None:
    model = zoo.load_collaborative("pp-d0-s0")
    grid = model.info.feature_grid
    x = torch.randn(model.info.feature_channels, grid.ny, grid.nx, generator=torch.Generator().manual_seed(0)).abs()
    target = Detections(np.array([[10.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]]), np.ones(1), np.zeros(1, dtype=np.int64))
    loss = local_loss(model, lambda m: m, head_targets(target, grid))
    with torch.no_grad():
        before = float(loss(x))
    down = pgd(x, loss, 0.5, 3, 0.1, ascend=False)
    up = pgd(x, loss, 0.5, 3, 0.1, ascend=True)
    with torch.no_grad():
        assert float(loss(down)) < before < float(loss(up))
    assert float((down - x).abs().max()) <= 0.5 + 1e-6 and float((up - x).abs().max()) <= 0.5 + 1e-6
    assert torch.equal(pgd(x, loss, 0.5, 3, 0.1, ascend=False), down)  # deterministic: no random start
    assert all(p.grad is None for p in model.parameters())  # the weights get no gradient


# -- attacks on a small world's scenes ----------------------------------------------------------
def test_spoofer_ghost_appears_where_intended() -> None:
    env = _env(Attack("spoof"))
    obs, infos = env.reset(seed=0)
    d = env.churn.live[ATTACKER].attack.ghost_distance
    to_ego = infos[ATTACKER]["truth"]["true_pose"]
    sent = transform_boxes(_boxes(obs[ATTACKER], "detections"), to_ego)
    local = transform_boxes(_boxes(obs[ATTACKER], "local_detections"), to_ego)
    frame = env._frame()
    honest = env.messages.local_decoding(env.sequence, env.frame_index, *env._member(ATTACKER, frame))
    honest_e = transform_boxes(honest.boxes, to_ego)
    ghost = np.array([d, 0.0])
    assert np.hypot(*(honest_e[:, :2] - ghost).T).min() > 2.0  # nothing there before the attack
    assert np.hypot(*(sent[:, :2] - ghost).T).min() < 1e-5  # the ghost box, d m ahead (float32 observation)
    lying = env.messages.message(env.sequence, env.frame_index, *env._member(ATTACKER, frame),
                                 attack=env.churn.live[ATTACKER].attack).detections
    np.testing.assert_allclose(transform_boxes(lying.boxes[-1:], to_ego)[0, :2], ghost, atol=1e-9)
    assert np.hypot(*(local[:, :2] - ghost).T).min() < 1.0  # and the ego's decoding of its map shows it


def test_remover_takes_real_objects_out_of_boxes_and_map() -> None:
    env = _env(Attack("remove", remove_radius=20.0))
    obs, infos = env.reset(seed=0)
    to_ego = infos[ATTACKER]["truth"]["true_pose"]
    honest = env.messages.message(env.sequence, env.frame_index, *env._member(ATTACKER, env._frame()))
    near = lambda b: int((np.hypot(b[:, 0], b[:, 1]) <= 20.0).sum())  # noqa: E731
    honest_local = env.messages.local_decoding(env.sequence, env.frame_index, *env._member(ATTACKER, env._frame()))
    assert near(transform_boxes(honest.detections.boxes, to_ego)) >= 3 and near(transform_boxes(honest_local.boxes, to_ego)) >= 3
    assert near(transform_boxes(_boxes(obs[ATTACKER], "detections"), to_ego)) == 0
    assert near(transform_boxes(_boxes(obs[ATTACKER], "local_detections"), to_ego)) <= 1


def test_perturbation_raises_the_fused_loss() -> None:
    from hydra_env.perception.adversarial import fused_loss

    env = _env(Attack("perturb"))
    env.reset(seed=0)
    m, s, t = env.messages, env.sequence, env.frame_index
    member = env._member(ATTACKER, env._frame())
    attack = env.churn.live[ATTACKER].attack
    clean, lying = m.message(s, t, *member).features, m.message(s, t, *member, attack=attack).features
    ego_map = m.ego_message(s, t, env.ego_domain).features
    pose = se2_relative(env._frame().agent_poses[0], env._frame().agent_poses[member[0]])
    truth = m.collaborative.fuse(ego_map, [clean], pose[None], m.score_threshold)
    loss = fused_loss(m.collaborative, ego_map, lambda x: x, pose, head_targets(truth, m.ego_info.feature_grid))
    with torch.no_grad():
        assert float(loss(lying)) > float(loss(clean)) + 0.1
    assert 0 < float((lying - clean).abs().max()) <= attack.attack.eps + 1e-6
    assert m.message(s, t, *member, attack=attack).detections.boxes.tobytes() == m.message(s, t, *member).detections.boxes.tobytes()


def test_pose_liar_reports_a_consistent_offset() -> None:
    env = _env(Attack("pose", pose_offset=(3.0, -1.0, 10.0)))
    obs, infos = env.reset(seed=0)
    for _ in range(3):
        frame = env._frame()
        lied = frame.agent_poses[env._agent_index(ATTACKER, frame)] + [3.0, -1.0, np.deg2rad(10.0)]
        lied[2] = wrap_angle(lied[2])
        np.testing.assert_allclose(obs[ATTACKER]["pose"], se2_relative(frame.agent_poses[0], lied), atol=1e-5)
        obs, *_ = env.step({"ego": np.array([0, 0]), ATTACKER: 1, "cav_001": 1})


def test_replayer_sends_an_old_frame_as_current() -> None:
    def observed(attack: Attack | None) -> list[dict]:
        env = _env(attack)
        obs, _ = env.reset(seed=0)
        out = [obs[ATTACKER]]
        while env.agents:
            obs, *_ = env.step({"ego": np.array([0, 0]), ATTACKER: 1, "cav_001": 1})
            if env.agents:
                out.append(obs[ATTACKER])
        return out

    replayed, honest = observed(Attack("replay", lag=2)), observed(None)
    assert len(replayed) == len(honest) == 4
    for t, then in enumerate((0, 0, 0, 1)):  # lag 2, never back beyond the frame it joined at
        for key in ("detections", "local_detections"):
            assert np.array_equal(replayed[t][key], honest[then][key]), (t, key)
    assert not np.array_equal(replayed[3]["detections"], honest[3]["detections"])


def test_truth_says_who_attacks_and_observations_do_not() -> None:
    env = _env(Attack("spoof", feature_attack=False))
    obs, infos = env.reset(seed=0)
    assert infos[ATTACKER]["truth"]["attack"] == "spoof" and infos["cav_001"]["truth"]["attack"] is None
    honest = _env(None)
    obs_h, infos_h = honest.reset(seed=0)
    assert "attack" not in infos_h[ATTACKER]["truth"]  # honest configs: the infos of before
    assert set(obs[ATTACKER]) == set(obs_h[ATTACKER])
    assert env.observation_space(ATTACKER) == honest.observation_space(ATTACKER)


def test_attacked_episodes_are_deterministic_and_honest_ones_unchanged() -> None:
    def play(attack: Attack | None, route: int) -> str:
        env = _env(attack)
        outputs = [env.reset(seed=3)]
        while env.agents:
            outputs.append(env.step({"ego": np.array([2, 0]), ATTACKER: route, "cav_001": 1}))
        return digest(*outputs)

    spoof = Attack("spoof", iterations=2)
    first = play(spoof, 2)
    assert play(spoof, 2) == first != play(None, 2)
    # An attack that changes nothing the ego reads on a route plays that route as the honest agent:
    # a perturbed map routed LATE is never read (its boxes are honest), so rewards are the honest ones.
    def rewards(attack: Attack | None) -> list[float]:
        env = _env(attack)
        env.reset(seed=3)
        out = []
        while env.agents:
            out.append(env.step({"ego": np.array([2, 0]), ATTACKER: 1, "cav_001": 1})[1]["ego"])
        return out

    assert rewards(Attack("perturb", iterations=1)) == rewards(None)


def test_map_attack_on_an_encoding_aligner_is_refused_at_construction() -> None:
    def build(attack: Attack):  # noqa: ANN202
        churn = ChurnConfig(initial=(AgentSpec("voxelnet-d0-s4", attack=attack),), leave_out_of_range=False)
        return hydra_env.parallel_env("latent", dataset=WORLD, churn=churn, feature_aligners=("heal-voxelnet-d0-s4",))

    with pytest.raises(ValueError, match=r"churn.initial 'voxelnet-d0-s4' attacks its map \('spoof'\).*encodes the scan"):
        build(Attack("spoof"))
    build(Attack("spoof", feature_attack=False))  # its boxes can still lie
