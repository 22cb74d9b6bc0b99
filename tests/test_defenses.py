"""Defenses against lying collaborators (issue 31, items 2-3): their formulas by hand, their rules,
the env left as it was by the consensus' test fusions, and the bench's detection metrics."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import hydra_env
from hydra_env import EGO
from hydra_env.bench.attack_report import _auc, _tpr_at, attack_of, detection_records, recovery_records, roc
from hydra_env.collab.occupancy import box_evidence, evidence_cells, ray_evidence
from hydra_env.config import ATTACK_KINDS, AgentSpec, Attack, ChurnConfig, attack_churn, make_config
from hydra_env.core.detections import Detections
from hydra_env.data import DatasetConfig
from hydra_env.env.spaces import pack_detections
from policies.defenses import Consensus, OccupancyGuard, SoftAPGuard, box_set_jaccard, free_space_score
from policies.hydra import domain_score

WORLD = DatasetConfig(seed=9100, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))


def _box(x: float, y: float, length: float = 4.0, width: float = 2.0) -> list[float]:
    return [x, y, 0.8, length, width, 1.6, 0.0]


# -- formulas by hand ---------------------------------------------------------------------------
def test_box_set_jaccard_by_hand() -> None:
    a = np.array([_box(0, 0), _box(10, 0), _box(20, 0)])
    b = np.array([_box(0.2, 0), _box(30, 0)])  # one match (IoU 0.9), two and one unmatched
    assert box_set_jaccard(a, b) == pytest.approx(1 / (3 + 2 - 1))
    assert box_set_jaccard(a, a) == 1.0 and box_set_jaccard(a[:0], a[:0]) == 1.0 and box_set_jaccard(a, a[:0]) == 0.0
    assert box_set_jaccard(a, np.array([_box(1.5, 0)]), match_iou=0.5) == 0.0  # IoU 0.45 is no match


def test_ray_evidence_and_box_evidence_by_hand() -> None:
    # One ray from a sensor 2 m up to a ground point 10 m ahead: z = 2 (1 - x / 10) is in the body band
    # [0.3, 1.4] for x in [3, 8.5]; samples every 0.25 m at x = 0.125 + 0.25 k, from the self radius (3 m)
    # on: 3.125 ... 8.375, 22 samples in the cell row of y = 0 (row 96 of 192). A point at body height hits.
    points = np.array([[10.0, 0.0, 0.0], [20.0, 0.2, 1.0]])
    passes, hits = ray_evidence(points, 2.0, cell=0.5, extent=48.0)
    assert passes.shape == hits.shape == (evidence_cells(48.0), evidence_cells(48.0)) == (192, 192)
    ray1 = passes[96, 102:113].sum()  # cells x in [3, 8.5)
    assert ray1 == 22 and passes[96, :102].sum() == 0
    assert hits.sum() == 1 and hits[96, int((20.0 + 48) / 0.5)] == 1
    # A 2 m x 0.5 m box centred at (4, 0.25) covers x cells [3, 5) of row 96: samples 3.125 ... 4.875.
    p, h = box_evidence(np.array([[4.0, 0.25, 0.8, 2.0, 0.5, 1.6, 0.0]]), (passes, hits), 0.5, 48.0)
    assert p.tolist() == [8] and h.tolist() == [0]
    p, h = box_evidence(np.array([[20.25, 0.25, 0.8, 1.0, 1.0, 1.6, np.pi / 4]]), (passes, hits), 0.5, 48.0)
    assert h.tolist() == [1]


def test_roc_auc_and_tpr_at_a_false_positive_rate_by_hand() -> None:
    pos, neg = np.array([0.9, 0.8, 0.2]), np.array([0.1, 0.3, 0.5, 0.7])
    assert _auc(pos, neg) == pytest.approx(9 / 12)
    assert _tpr_at(pos, neg, 0.0) == pytest.approx(2 / 3) and _tpr_at(pos, neg, 0.5) == pytest.approx(2 / 3)
    assert _tpr_at(pos, neg, 1.0) == 1.0
    fpr, tpr = roc(pos, neg)
    assert fpr[0] == tpr[0] == 0.0 and fpr[-1] == tpr[-1] == 1.0 and np.all(np.diff(fpr) >= 0)
    assert attack_of("attack=spoof") == "spoof" and attack_of("k=3") is None


def test_detection_and_recovery_records_by_hand() -> None:
    from hydra_env.bench.jobs import EpisodeResult, Job, StepRecord

    empty = (np.zeros((0, 7), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int8))

    def step(routes: dict, attacks: dict, suspicion: dict) -> StepRecord:
        return StepRecord(empty, empty[::2], 1.0, len(routes), routes, {a: "H_P" for a in routes}, {}, {}, 0.0,
                          attacks=attacks, suspicion=suspicion)

    job = Job("attack", 0.0, 0, 2, (), tag="attack=spoof")
    steps = [step({"a": "DROP", "b": "LATE", "c": "DROP"}, {"a": "spoof"}, {"a": 3.0, "b": 1.0, "c": 2.0}),
             step({"a": "LATE", "b": "LATE", "c": "LATE"}, {"a": "spoof"}, {"a": 0.5, "b": 0.2, "c": 0.1})]
    (row,) = detection_records([EpisodeResult(job, "guard", steps)])
    assert (row["attacker_frames"], row["tpr"], row["honest_frames"], row["fpr"]) == (2, 0.5, 4, 0.25)
    assert row["auc"] == pytest.approx(6 / 8) and row["tpr_at_3"] == 0.5  # 3.0 above all 4 honest, 0.5 above 2
    assert detection_records([EpisodeResult(Job("latent", 0.0, 0, 2, ()), "guard", steps)]) == []
    # The attack-free twin's agent-frames join the negatives: there the same agent "a", honest, scores 3.5,
    # so 3.0 no longer clears every honest score (AUC (5 + 3) / 12) and nothing is caught at 3 % FPR.
    twin = EpisodeResult(Job("attack", 0.0, 0, 2, (), tag="attack=none"), "guard",
                         [step({"a": "DROP", "b": "LATE"}, {}, {"a": 3.5, "b": 0.0})])
    rows = {r["attack"]: r for r in detection_records([EpisodeResult(job, "guard", steps), twin])}
    assert rows["spoof"]["auc"] == pytest.approx(8 / 12) and rows["spoof"]["tpr_at_3"] == 0.0
    assert (rows["spoof"]["tpr"], rows["spoof"]["fpr"]) == (0.5, 0.25)  # the DROP rates stay per job
    assert rows["none"]["fpr"] == 0.5 and rows["none"]["attacker_frames"] == 0
    fpr, tpr = roc(np.array([3.0, 0.5]), np.array([1.0, 2.0, 0.2, 0.1, 3.5, 0.0]))
    from hydra_env.bench.attack_report import roc_curves as curves

    got = curves([EpisodeResult(job, "guard", steps), twin])[(0.0, "spoof", "guard")]
    np.testing.assert_array_equal(got[0], fpr)
    np.testing.assert_array_equal(got[1], tpr)

    def table(ap: float):  # noqa: ANN202 - an APTable whose AP@0.5 total is ``ap``
        class T:
            def get(self, iou: float) -> float:
                return ap
        return T()

    tables = {("attack", 0.0, "attack=none", "hydra"): table(0.8), ("attack", 0.0, "attack=spoof", "hydra"): table(0.6),
              ("attack", 0.0, "attack=spoof", "guard"): table(0.75), ("attack", 0.0, "attack=none", "guard"): table(0.79)}
    rec = {r["policy"]: r for r in recovery_records({"tables": tables})}
    assert rec["guard"]["reference_lost"] == pytest.approx(0.2) and rec["guard"]["recovered"] == pytest.approx(0.75)
    assert rec["hydra"]["recovered"] == 0.0 and rec["guard"]["ap0.5_attack_free"] == 0.79


# -- rules ----------------------------------------------------------------------------------------
def _observation(own: np.ndarray, local: np.ndarray) -> dict:
    d = lambda b: Detections(np.asarray(b, dtype=np.float64).reshape(-1, 7), np.full(len(b), 0.9),  # noqa: E731
                             np.zeros(len(b), dtype=np.int64))
    return {**pack_detections("detections", d(own), 16), **pack_detections("local_detections", d(local), 16),
            "pose": np.zeros(3, np.float32)}


def test_softap_guard_drops_a_readable_map_that_disagrees_with_its_boxes() -> None:
    boxes = np.array([_box(5 * i, 3) for i in range(6)])
    agree, foreign, disagree = _observation(boxes, boxes), _observation(boxes, boxes[:0]), _observation(boxes, boxes[:1])
    scores = [domain_score(o) for o in (agree, foreign, disagree)]
    assert scores[0] >= 0.2 and scores[1] < 0.02 and 0.02 <= scores[2] < 0.2  # the three cases of the rule
    guard = SoftAPGuard()
    routes = [int(guard.route(a, o)) for a, o in (("a", agree), ("b", foreign), ("c", disagree))]
    assert routes == [2, 1, 0]  # INTERMEDIATE, LATE (another domain: HyDRA's route), DROP
    assert guard.explain()["suspicion"]["c"] == pytest.approx(1 - scores[2])
    assert guard.explain()["suspicion"]["b"] == 0.0  # another domain's map is no evidence
    with pytest.raises(ValueError, match="SoftAPGuard: readable"):
        SoftAPGuard(readable=2.0)


def test_occupancy_guard_drops_the_spoofer_and_keeps_honest_agents() -> None:
    env = hydra_env.parallel_env("attack", dataset=WORLD, churn=attack_churn("spoof"), observe_ray_evidence=True,
                                 max_boxes=64)
    obs, infos = env.reset(seed=0)
    guard = OccupancyGuard()
    guard.reset(env)
    actions = guard.act(obs, infos)
    liar = next(a for a in env.agents if a != EGO and infos[a]["truth"]["attack"])
    assert actions[liar] == 0 and all(actions[a] != 0 for a in env.agents if a not in (EGO, liar))
    score = guard.explain()["suspicion"]
    assert score[liar] >= 150 > max(v for a, v in score.items() if a != liar)
    with pytest.raises(ValueError, match="observe_ray_evidence=True"):
        free_space_score(obs[liar], {k: v for k, v in obs[EGO].items() if not k.startswith("ray_")})


def test_consensus_fusions_leave_the_env_as_it_was() -> None:
    def play(consensus: bool) -> list:
        env = hydra_env.parallel_env("attack", dataset=WORLD, churn=attack_churn("perturb", 0.4), max_boxes=32)
        obs, infos = env.reset(seed=1)
        policy = Consensus()
        policy.reset(env)
        out = []
        while env.agents:
            actions = policy.act(obs, infos) if consensus else None
            actions = actions if consensus else out_actions.pop(0)
            obs, rewards, _, _, infos = env.step(actions)
            out.append((actions, rewards["ego"], obs[EGO]["detections"].tobytes()))
        return out

    out_actions: list = []
    with_tests = play(True)
    out_actions.extend(a for a, _, _ in with_tests)
    assert play(False) == with_tests  # the same plans stepped without the test fusions give the same episode


def test_attack_preset_and_shuffled_joins() -> None:
    cfg = make_config("attack", 0.4, attack="remove")
    assert [s.attack.kind if s.attack else None for s in cfg.churn.initial] == ["remove", None, None]
    assert cfg.churn.shuffle_initial and make_config("attack").churn.initial[0].attack.kind == "spoof"
    with pytest.raises(ValueError, match="'attack' preset"):
        make_config("latent", attack="spoof")
    with pytest.raises(ValueError, match="attack_churn.attack"):
        attack_churn("jam")
    assert set(ATTACK_KINDS) == {"spoof", "remove", "perturb", "pose", "replay"}
    models = set()
    for seed in range(6):
        env = hydra_env.parallel_env("attack", dataset=WORLD, churn=attack_churn(Attack("pose")))
        _, infos = env.reset(seed=seed)
        models.add(next(a for a in env.agents if a != EGO and infos[a]["truth"]["attack"]))
    assert len(models) > 1  # the liar's id varies by episode
    with pytest.raises(ValueError, match="ChurnConfig.shuffle_initial"):
        ChurnConfig(initial=(AgentSpec("pp-d0-s0"),), shuffle_initial=1)  # type: ignore[arg-type]


def test_attack_experiment_pairs_every_attack_with_its_attack_free_episode() -> None:
    from hydra_env.bench.experiments import EXPERIMENTS, sweep_jobs
    from hydra_env.bench.sweep import ATTACK_SETTINGS, grid_jobs

    exp = EXPERIMENTS["attack"]
    jobs = sweep_jobs(exp)
    assert len(jobs) == len(ATTACK_SETTINGS) * 2 * 5 == grid_jobs(exp.presets, exp.noises, 5, 1, exp.frames, 8)
    assert [j.tag for j in jobs[:6]] == [f"attack={k}" for k in ATTACK_SETTINGS]
    churns = [dict(j.overrides)["churn"] for j in jobs[:6]]
    assert all(s.attack is None for s in churns[0].initial)
    for kind, churn in zip(ATTACK_SETTINGS[1:], churns[1:]):
        assert [s.attack.kind if s.attack else None for s in churn.initial] == [kind, None, None]
        assert [s.model for s in churn.initial] == [s.model for s in churns[0].initial] and churn.shuffle_initial
    assert {"softap_guard", "consensus", "occupancy_guard", "pose_guard", "pose_repair", "learned_guard", "oracle_guard",
            "hydra"} <= set(exp.policies)


def test_free_space_conflicts_by_hand() -> None:
    from hydra_env.collab.occupancy import free_space_conflicts, pass_density

    evidence = ray_evidence(np.array([[10.0, 0.0, 0.0], [20.0, 0.2, 1.0]]), 2.0, cell=0.5, extent=48.0)
    boxes = np.array([[4.0, 0.25, 0.8, 2.0, 0.5, 1.6, 0.0], [20.25, 0.25, 0.8, 1.0, 1.0, 1.6, 0.0]])
    density, hits = pass_density(boxes, evidence, 0.5, 48.0)
    assert density[0] == pytest.approx(8 / 4) and hits.tolist() == [0, 1]  # 8 passes over 4 cells; one hit
    assert free_space_conflicts(boxes, evidence, 1.5, 48.0).tolist() == [True, False]
    assert free_space_conflicts(boxes, evidence, 3.0, 48.0).tolist() == [False, False]


def test_pose_guard_measures_a_reported_pose_against_the_boxes() -> None:
    from hydra_env.geometry.transforms import se2_inverse, transform_boxes
    from policies.defenses import PoseGuard, pose_correction

    rng = np.random.default_rng(0)
    world = np.array([_box(x, y) for x, y in rng.uniform(-30, 30, (8, 2))])  # ego frame
    truth = np.array([5.0, -3.0, 0.2])  # the collaborator in the ego frame
    own = transform_boxes(world, se2_inverse(truth))  # its boxes in its own frame
    ego = {**pack_detections("detections", Detections(world, np.full(8, 0.9), np.zeros(8, dtype=np.int64)), 16)}

    def observed(reported: np.ndarray) -> dict:
        return {**_observation(own, own), "pose": reported.astype(np.float32)}

    lied = truth + np.array([2.0, 2.0, np.deg2rad(5.0)])
    shift, turn = pose_correction(observed(lied), ego)
    assert shift > 2.0 and turn == pytest.approx(5.0, abs=0.5)
    assert pose_correction(observed(truth), ego)[0] < 0.05
    guard = PoseGuard()
    guard.act({EGO: ego, "honest": observed(truth), "liar": observed(lied)}, {})
    assert guard.explain()["routes"] == {"honest": "INTERMEDIATE", "liar": "DROP"}
    assert guard.explain()["suspicion"]["liar"] > 1.0 > guard.explain()["suspicion"]["honest"]
    assert pose_correction(observed(truth), {**pack_detections("detections", Detections.empty(), 16)}) is None


def test_occupancy_filter_removes_the_spoofed_ghost() -> None:
    from hydra_env.bench.policy_strings import parse_policy
    from hydra_env.collab.occupancy import BOX_FILTER_DENSITY

    def final_near_ghost(threshold: float | None, far: bool = False) -> tuple[int, int, float]:
        churn = attack_churn("spoof")
        if far:  # a ghost 28 m ahead, where few of the ego's rays cross it at body height
            churn = replace(churn, initial=(replace(churn.initial[0], attack=replace(churn.initial[0].attack,
                                                                                     ghost_distance=(28.0, 28.0))),
                                            *churn.initial[1:]))
        env = hydra_env.parallel_env("attack", dataset=WORLD, churn=churn, occupancy_filter=threshold)
        obs, infos = env.reset(seed=0)
        liar = next(a for a in env.agents if a != EGO and infos[a]["truth"]["attack"])
        env.step({EGO: np.array([0, 0]), **{a: 1 for a in env.agents if a != EGO}})  # everyone LATE
        distance = env.churn.live[liar].attack.ghost_distance
        final = env.last.final.boxes
        return int((np.hypot(*(final[:, :2] - np.array([distance, 0.0])).T) < 1.0).sum()), len(final), distance

    (kept, n_off, _), (gone, n_on, _) = final_near_ghost(None), final_near_ghost(BOX_FILTER_DENSITY)
    assert kept == 1 and gone == 0 and n_on < n_off
    (far_kept, _, distance), (far_150, _, _), (far_gone, _, _) = (final_near_ghost(t, far=True)
                                                                  for t in (None, 150.0, BOX_FILTER_DENSITY))
    assert distance == 28.0 and far_kept == 1 and far_150 == 1 and far_gone == 0  # 150 lets a far ghost through
    assert dict(parse_policy("occupancy_filter").env) == {"occupancy_filter": BOX_FILTER_DENSITY}
    assert dict(parse_policy("repair").env) == {"pose_check": 1.5, "occupancy_filter": BOX_FILTER_DENSITY}
    with pytest.raises(ValueError, match="EnvConfig.occupancy_filter"):
        make_config("latent", occupancy_filter=-1.0)


def test_attack_oracle_drops_exactly_the_true_attacker() -> None:
    from policies.defenses import AttackOracle
    from policies.hydra import HyDRA

    env = hydra_env.parallel_env("attack", dataset=WORLD, churn=attack_churn("spoof"))
    obs, infos = env.reset(seed=2)
    hydra = HyDRA()
    hydra.reset(env)
    liar = next(a for a in env.agents if a != EGO and infos[a]["truth"]["attack"])
    plain = hydra.act(obs, infos)
    assert plain[liar] == 1  # HyDRA's classifier sends the spoofer LATE
    for route, code in (("drop", 0), ("late", 1), ("intermediate", 2)):
        oracle = AttackOracle(route=route)
        oracle.reset(env)
        got = oracle.act(obs, infos)
        assert got[liar] == code
        assert all(np.array_equal(got[a], plain[a]) for a in env.agents if a != liar)  # HyDRA's routes for the honest
    for bad in ("DROP", "fuse", 2, None):
        with pytest.raises(ValueError, match="AttackOracle: route must be one of"):
            AttackOracle(route=bad)
    from hydra_env.bench.policy_strings import parse_policy

    fuse = parse_policy("oracle_fuse")
    assert (fuse.target, fuse.kwargs) == ("policies.defenses:AttackOracle", {"route": "intermediate"})
    assert fuse.build()._liar_route == 2 and parse_policy("oracle_guard").build()._liar_route == 0


def test_pose_check_fuses_the_pose_liar_where_its_boxes_say() -> None:
    """EnvConfig.pose_check: AG-PGO without the prior re-poses a collaborator whose boxes contradict
    its report (the 2 m, 2 m, 5 deg liar), so its map is fused near its true pose; honest agents keep
    their reports; off (None) is today's fusion; a bad value is refused naming the field."""
    from hydra_env.geometry.transforms import se2_relative

    def placements(check: float | None) -> tuple[dict, dict, str]:
        env = hydra_env.parallel_env("attack", dataset=WORLD, churn=attack_churn("pose"), pose_check=check)
        obs, infos = env.reset(seed=0)
        liar = next(a for a in env.agents if a != EGO and infos[a]["truth"]["attack"])
        frame = env._frame()
        true = {a: se2_relative(frame.agent_poses[0], frame.agent_poses[env._agent_index(a, frame)])
                for a in env.agents if a != EGO}
        env.step({EGO: np.array([2, 0]), **{a: 2 for a in env.agents if a != EGO}})  # AG-PGO, all INTERMEDIATE
        return {a: env.last.used[a] for a in true}, true, liar

    used_off, true, liar = placements(None)
    used_on, _, _ = placements(1.5)
    err = lambda used, a: float(np.hypot(*(used[a][:2] - true[a][:2])))  # noqa: E731
    assert err(used_off, liar) > 2.0 and err(used_on, liar) < 0.5  # the lie is undone
    for a in true:
        if a != liar:
            np.testing.assert_array_equal(used_on[a], used_off[a])  # honest agents: untouched
    with pytest.raises(ValueError, match="pose_check"):
        make_config("attack", pose_check=-1.0)
