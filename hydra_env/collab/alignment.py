"""Pose alignment in the ego frame: CoAlign's agent-object graph and HyDRA's anchor-guided PGO (AG-PGO).

Both build a :class:`~hydra_env.collab.pose_graph.PoseGraph` from detections and solve it with the
one shared solver; the ego pose is the identity ``(0, 0, 0)`` and fixed, and every pose in and out
is a collaborator's pose ``(x, y, yaw)`` in the ego frame.

* :func:`coalign` (CoAlign ``box_align_v2``): all boxes, the ego's too, projected into the ego frame
  with the reported poses; boxes of *different* agents and the same class within
  ``cluster_distance`` linked, linked groups are landmarks (one box per agent: the one nearest the
  group's mean; groups seen by one agent dropped); landmark initial pose = group mean (circular
  mean for yaw). Landmarks and the collaborators tied to the ego through landmarks are variable;
  one edge per kept box with identity information (CoAlign without its uncertainty head); no robust
  kernel by default, as CoAlign. Abandoned (reported poses kept) with fewer than ``min_landmarks``
  landmarks or when at least ``max_unstable_fraction`` of them have a yaw spread above
  ``yaw_var_threshold`` (CoAlign's guards). Vehicles' and trucks' headings (``axial_labels``) are
  compared modulo pi in that guard, in the landmark's initial yaw and in the edge residual
  (``PoseGraph.axial_edges``): our heads flip some vehicles by pi, which CoAlign's full-circle rule
  (``axial_labels=()``) reads as unstable yaw, abandoning 65 % of the bench's frames (held-out
  worlds 7001-7005, latent, sigma 0); modulo pi it runs in all of them.
* :func:`ag_pgo` (the paper, Sec. AG-PGO): stage-1 boxes are *fixed* anchors; only the LATE agents'
  poses are variable. Per agent, its boxes projected with its current pose are matched one-to-one to
  anchors of the same class (Hungarian on centre distance, gated by ``match_distance`` and, for
  classes with a meaningful heading, ``match_yaw``); information ``c_aux^gamma c_anchor^beta I``.
  Agents with fewer than ``min_matches`` matches keep their reported pose. With ``prior_std`` (an
  extension beyond the paper, see Decisions) each LATE agent's pose also gets a unary prior on its
  reported pose; without it (``None``) this is the paper's AG-PGO, unchanged.

Decisions
---------
* **Robust kernel for AG-PGO: Cauchy, delta 0.5** (on ``sqrt(chi2)``, i.e. about metres). Wrong
  associations are gross (metres, not centimetres); Cauchy is redescending, so a 3 m outlier keeps a
  weight of about 0.03 and a pull of about 0.08 m, whereas Huber keeps a constant pull of ``delta``
  per outlier and biases the pose. Its non-convexity is harmless here: the anchors are fixed and the
  reported pose starts within about a metre. Measured on the synthetic scenes of
  ``tests/test_alignment.py`` (3 agents, 30 anchors, 0.4 m / 0.4 deg pose noise, 10% of boxes 3 m
  off; mean of 20 scenes), one round: no kernel 0.204 m, Huber 0.5 0.062 m, Cauchy 1.0 0.050 m,
  Cauchy 0.5 0.026 m.
* **Two rounds** (``rounds=2``): match with the wide gate at the reported poses and solve, then
  re-match with the tight ``rematch_distance`` at the corrected poses and solve again from there.
  The second round drops the far outliers the kernel only down-weighted (0.021 m with any kernel on
  the scenes above) and picks up inliers the first gate missed, for ~3 more iterations. Outliers
  *inside* the tight gate are the kernel's job (10% of boxes 0.8 m off, two rounds: no kernel
  0.081 m, Huber 0.076 m, Cauchy 0.046 m).
* **Pedestrian yaw carries no information** (labels in ``yaw_free_labels``, default pedestrians): a
  pedestrian box is nearly square (0.8 x 0.6 m), so its heading is ambiguous by pi and even its axis
  is unreliable; wrapping modulo pi would still feed noise. Its edge's yaw row and column of the
  information are zero (the solver then holds a variable pedestrian landmark's yaw at its initial
  value), and matching ignores its yaw. Vehicles and trucks keep full-circle yaw (the detection head
  has a direction bin).
* **Covariance** of a corrected agent is the solver's marginal covariance times its a-posteriori
  variance factor (``chi2 / dof``), since identity / score information is not calibrated in metres;
  agents not corrected get ``UNCORRECTED_VARIANCE * I``. With a prior the graph is in metres (next
  item) and the covariance is the solver's marginal covariance itself; it already holds the report,
  so a filter that also updates with the report (the env's smoothing) counts the report twice.
* **Prior on the reported pose (extension beyond the paper; ``ag_pgo(..., prior_std=...)``).** The
  paper's AG-PGO trusts any ``min_matches`` anchors completely, so at pose noise 0 it moves exact
  poses (about 0.09 m / 0.23 deg rms in the ``latent`` preset, about -0.03 AP@0.5). With ``prior_std``
  each solve adds, per LATE agent, the unary factor ``r = x_i (-) reported_i`` with information
  ``diag(1 / s^2)``, ``s = max(prior_std, floor)``, and the edges are put in metres:
  ``Omega_ik = c_aux^gamma c_anchor^beta I / anchor_std^2`` (the Cauchy delta divided by
  ``anchor_std`` too, so the robust weights are the paper's). ``anchor_std = 0.12`` m per unit
  weight was calibrated on worlds 8101-8103 (neither the bench's, a training, validation nor
  evaluation seed) at pose noise 0: ``mean(err^2 / H^-1)`` of the paper's solutions gave 0.14 m (x),
  0.11 m (y) and 0.12 (yaw), where the a-posteriori variance factor claims about 0.10. A typical
  LATE agent there (10.6 matches, mean weight 0.36) then has anchor evidence of about 0.06 m per
  axis and 0.2 deg. Consequences: few or weak matches carry little information and leave an exact
  report where it is; a 0.4 m / 0.4 deg report (prior 0.4 m / 0.4 deg) is still pulled to the
  anchors; a consistent shift ``b`` of all anchors moves a report by ``b * I_e / (I_e + 1 / s^2)``
  (``I_e`` the anchors' information). The floors (``prior_min_pos_std`` 0.02 m,
  ``prior_min_yaw_std`` 0.05 deg) keep the prior finite, so a report that claims exactness but is
  wrong can still be corrected by evidence of comparable precision (at the typical weight 0.36,
  about 100 matches correct half a position error, and about 30 boxes 40 m away half a yaw error);
  they trade that against bias: with a 0.05 m position floor, 10 such matches of a 0.3 m shifted
  anchor set move an exact pose 0.12 m, with 0.02 m 0.03 m. On worlds 8101-8103 (``latent``, H_P
  INTERMEDIATE, X_P LATE) AP@0.5 / 0.7 at sigma 0: no alignment 0.708 / 0.372, paper 0.673 / 0.351,
  prior 0.708 / 0.372; at sigma 0.4: 0.459 / 0.161, 0.607 / 0.297, 0.619 / 0.299 (floors 0.02 m or
  0.05 m and 0.02 or 0.05 deg change these by at most 0.002).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from hydra_env.core.checks import check_field
from hydra_env.collab.pose_graph import PoseGraph, PoseGraphConfig, PoseGraphResult, solve_pose_graph, wrap_axial
from hydra_env.geometry.transforms import transform_boxes, wrap_angle
from hydra_env.core.detections import Detections

__all__ = ["AGPGOConfig", "AlignmentResult", "CoAlignConfig", "UNCORRECTED_VARIANCE", "ag_pgo", "coalign",
           "matched_boxes"]

UNCORRECTED_VARIANCE = 1e6
"""Diagonal of the covariance reported for an agent whose pose was not corrected (m^2, rad^2)."""

_IDENTITY = np.zeros(3)


def _number(value: object, low: float, strict: bool = False) -> bool:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        return False
    return value > low if strict else value >= low


def _check_common(c: str, cfg: CoAlignConfig | AGPGOConfig) -> None:
    check_field(_number(cfg.min_score, 0.0) and cfg.min_score <= 1.0, c, "min_score", cfg.min_score, "in [0, 1]")
    ok = isinstance(cfg.yaw_free_labels, tuple) and all(isinstance(v, int) for v in cfg.yaw_free_labels)
    check_field(ok, c, "yaw_free_labels", cfg.yaw_free_labels, "a tuple of int labels")
    check_field(isinstance(cfg.solver, PoseGraphConfig), c, "solver", cfg.solver, "a PoseGraphConfig")


@dataclass(frozen=True)
class CoAlignConfig:
    """CoAlign's clustering, guards and solver settings (``box_align_v2`` defaults)."""

    cluster_distance: float = 1.5  # m, between boxes of different agents
    min_landmarks: int = 4  # abandon with fewer (CoAlign: <= 3)
    yaw_var_threshold: float = 0.2  # rad^2, a landmark's yaw spread above this is unstable
    max_unstable_fraction: float = 0.5  # abandon when at least this fraction of landmarks is unstable
    min_score: float = 0.2  # boxes below are not used
    yaw_free_labels: tuple[int, ...] = (1,)  # labels whose box yaw carries no information (pedestrians)
    axial_labels: tuple[int, ...] = (0, 2)
    """Labels whose heading is compared modulo pi in the yaw guard, the landmark's initial yaw and the
    edge residual (vehicles, trucks): a detector's pi flip is an ambiguity of the box, not a pose error.
    ``()`` is CoAlign's full-circle rule, which abandons most frames of our detectors."""
    solver: PoseGraphConfig = field(default_factory=lambda: PoseGraphConfig(max_iterations=1000, kernel="none"))

    def __post_init__(self) -> None:
        c = "CoAlignConfig"
        ok = isinstance(self.axial_labels, tuple) and all(isinstance(v, int) for v in self.axial_labels)
        check_field(ok, c, "axial_labels", self.axial_labels, "a tuple of int labels")
        check_field(_number(self.cluster_distance, 0.0, strict=True), c, "cluster_distance", self.cluster_distance,
                    "a finite number > 0")
        check_field(isinstance(self.min_landmarks, int) and self.min_landmarks >= 1, c, "min_landmarks",
                    self.min_landmarks, "an int >= 1")
        check_field(_number(self.yaw_var_threshold, 0.0, strict=True), c, "yaw_var_threshold", self.yaw_var_threshold,
                    "a finite number > 0")
        check_field(_number(self.max_unstable_fraction, 0.0, strict=True) and self.max_unstable_fraction <= 1.0, c,
                    "max_unstable_fraction", self.max_unstable_fraction, "in (0, 1]")
        _check_common(c, self)


@dataclass(frozen=True)
class AGPGOConfig:
    """AG-PGO matching gates, confidence exponents, rounds and solver settings."""

    match_distance: float = 3.0  # m, first-round gate on centre distance (at the reported pose)
    rematch_distance: float = 1.0  # m, gate of later rounds (at the corrected pose)
    match_yaw: float = math.radians(30.0)  # rad, yaw gate (not for yaw_free_labels)
    rounds: int = 2  # match -> solve rounds
    min_matches: int = 3  # an agent with fewer keeps its pose
    gamma: float = 1.0  # exponent of the agent box's score
    beta: float = 1.0  # exponent of the anchor's score
    min_score: float = 0.2  # agent boxes and anchors below are not used
    yaw_free_labels: tuple[int, ...] = (1,)
    solver: PoseGraphConfig = field(
        default_factory=lambda: PoseGraphConfig(max_iterations=50, kernel="cauchy", kernel_delta=0.5))
    # Used only with a prior (ag_pgo's prior_std; an extension beyond the paper):
    anchor_std: float = 0.12  # m (rad on the yaw row) of a unit-weight edge's residual: the edges' metric scale
    prior_min_pos_std: float = 0.02  # m, floor of a prior's x and y std
    prior_min_yaw_std: float = math.radians(0.05)  # rad, floor of a prior's yaw std

    def __post_init__(self) -> None:
        c = "AGPGOConfig"
        for name in ("match_distance", "rematch_distance", "match_yaw", "anchor_std", "prior_min_pos_std",
                     "prior_min_yaw_std"):
            v = getattr(self, name)
            check_field(_number(v, 0.0, strict=True), c, name, v, "a finite number > 0")
        check_field(isinstance(self.rounds, int) and self.rounds >= 1, c, "rounds", self.rounds, "an int >= 1")
        check_field(isinstance(self.min_matches, int) and self.min_matches >= 2, c, "min_matches", self.min_matches,
                    "an int >= 2")
        for name in ("gamma", "beta"):
            v = getattr(self, name)
            check_field(_number(v, 0.0), c, name, v, "a finite number >= 0")
        _check_common(c, self)


@dataclass(frozen=True, eq=False)
class AlignmentResult:
    """Collaborators' poses in the ego frame after alignment, per-agent covariance and flags, graph figures."""

    poses: np.ndarray  # (n, 3) corrected where ``corrected``, else as reported
    covariance: np.ndarray  # (n, 3, 3); UNCORRECTED_VARIANCE * I where not corrected
    corrected: np.ndarray  # (n,) bool
    n_matches: np.ndarray  # (n,) int, the agent's edges in the (last) graph it was solved in
    notes: tuple[str, ...]  # per agent: "corrected" or why not
    iterations: int  # solver iterations, all rounds
    n_landmarks: int
    n_edges: int
    abandoned: bool
    reason: str
    time_ms: float  # whole operator: projection, matching / clustering, solving

    @property
    def n_agents(self) -> int:
        return int(len(self.poses))


# ---------------------------------------------------------------------------------------------
# AG-PGO
# ---------------------------------------------------------------------------------------------


class _Prior(NamedTuple):
    """Unary priors of the LATE agents, one row per agent: mean (the reported pose) and information."""

    poses: np.ndarray  # (n, 3)
    information: np.ndarray  # (n, 3, 3) diag(1 / s^2), metric


def ag_pgo(anchors: Detections, late: Sequence[tuple[Detections, np.ndarray]],
           config: AGPGOConfig | None = None, prior_std: np.ndarray | None = None) -> AlignmentResult:
    """Correct the LATE agents' ``(detections, reported pose)`` against fixed ego-frame ``anchors`` (stage 1).

    ``prior_std`` (extension beyond the paper): ``(n, 3)`` std ``(x m, y m, yaw rad)`` of each agent's
    reported pose, its nominal localisation accuracy; every solve then holds the pose to its report
    with a unary prior of that strength (floored by the config) against edges in metres. ``None``
    (default) is the paper's AG-PGO.
    """
    t0 = time.perf_counter()
    cfg = config if config is not None else AGPGOConfig()
    reported, usable, notes = _reported(late)
    n = len(late)
    prior = None if prior_std is None else _Prior(reported, _prior_information(prior_std, n, cfg))
    poses = reported.copy()
    cov = np.tile(np.eye(3) * UNCORRECTED_VARIANCE, (n, 1, 1))
    corrected = np.zeros(n, dtype=bool)
    n_matches = np.zeros(n, dtype=np.int64)
    anchors = anchors.select(anchors.scores >= cfg.min_score)
    dets = [d.select(d.scores >= cfg.min_score) for d, _ in late]
    iterations = 0
    used: dict[int, np.ndarray] = {}  # agent -> anchors of its last successful solve
    if len(anchors) < cfg.min_matches:
        reason = f"{len(anchors)} anchors (< min_matches {cfg.min_matches})"
        return _finish(t0, reported, cov, corrected, n_matches, [reason if u else s for u, s in zip(usable, notes)],
                       0, len(anchors), 0, True, reason)
    for rnd in range(cfg.rounds):
        gate = cfg.match_distance if rnd == 0 else cfg.rematch_distance
        edges: list[tuple[int, np.ndarray, np.ndarray]] = []
        for i in range(n):
            if not usable[i] or (rnd > 0 and not corrected[i]):
                continue
            ia, ik = _match(dets[i], poses[i], anchors, gate, cfg.match_yaw, cfg.yaw_free_labels)
            if len(ia) >= cfg.min_matches:
                edges.append((i, ia, ik))
            elif rnd == 0:
                notes[i] = f"{len(ia)} matches (< min_matches {cfg.min_matches})"
                n_matches[i] = len(ia)
        if not edges:
            break
        for res, members in _solve_anchored(edges, dets, poses, anchors, cfg, prior):
            iterations += res.iterations
            if res.degenerate:
                for j in members:
                    if not corrected[edges[j][0]]:
                        notes[edges[j][0]] = f"degenerate: {res.reason}"
                continue
            metric = prior is not None or res.variance_factor is None  # with a prior H^-1 is in metres
            scale = 1.0 if metric else res.variance_factor
            for slot, j in enumerate(members):
                i, ia, ik = edges[j]
                poses[i] = res.agent_poses[slot]
                cov[i] = res.covariance[slot] * scale
                corrected[i] = True
                n_matches[i] = len(ia)
                notes[i] = "corrected"
                used[i] = ik
    n_landmarks = len(np.unique(np.concatenate(list(used.values())))) if used else 0
    n_edges = int(sum(len(v) for v in used.values()))
    return _finish(t0, poses, cov, corrected, n_matches, notes, iterations, n_landmarks, n_edges, False, "")


def _prior_information(prior_std: np.ndarray, n: int, cfg: AGPGOConfig) -> np.ndarray:
    """``(n, 3, 3)`` ``diag(1 / s^2)`` with ``s = max(prior_std, floor)`` per agent (the floor keeps it finite)."""
    std = np.asarray(prior_std, dtype=np.float64)
    if std.shape != (n, 3) or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ValueError(f"ag_pgo: prior_std must be a finite (n, 3) array >= 0 of (x m, y m, yaw rad) stds, one row "
                         f"per late agent (n={n}); got {prior_std!r}")
    floor = np.array([cfg.prior_min_pos_std, cfg.prior_min_pos_std, cfg.prior_min_yaw_std])
    info = np.zeros((n, 3, 3))
    info[:, [0, 1, 2], [0, 1, 2]] = 1.0 / np.maximum(std, floor) ** 2
    return info


def _solve_anchored(edges: list[tuple[int, np.ndarray, np.ndarray]], dets: list[Detections], poses: np.ndarray,
                    anchors: Detections, cfg: AGPGOConfig,
                    prior: _Prior | None) -> list[tuple[PoseGraphResult, list[int]]]:
    """One joint solve of all matched agents; per-agent solves instead if the joint graph is degenerate."""
    everyone = list(range(len(edges)))
    joint = _solve_group(everyone, edges, dets, poses, anchors, cfg, prior)
    if not joint.degenerate or len(edges) == 1:
        return [(joint, everyone)]
    return [(_solve_group([j], edges, dets, poses, anchors, cfg, prior), [j]) for j in everyone]


def _solve_group(members: list[int], edges: list[tuple[int, np.ndarray, np.ndarray]], dets: list[Detections],
                 poses: np.ndarray, anchors: Detections, cfg: AGPGOConfig, prior: _Prior | None) -> PoseGraphResult:
    """Solve the members' poses from their current ``poses``; with ``prior``, edges in metres plus the priors."""
    sel = [edges[j] for j in members]
    agent_idx = np.concatenate([np.full(len(ia), slot) for slot, (_, ia, _) in enumerate(sel)])
    anchor_idx = np.concatenate([ik for _, _, ik in sel])
    boxes = np.concatenate([dets[i].boxes[ia] for i, ia, _ in sel])
    c_aux = np.concatenate([dets[i].scores[ia] for i, ia, _ in sel])
    labels = np.concatenate([dets[i].labels[ia] for i, ia, _ in sel])
    weight = c_aux ** cfg.gamma * anchors.scores[anchor_idx] ** cfg.beta
    agents = [i for i, _, _ in sel]
    information = _information(weight, labels, cfg.yaw_free_labels)
    solver, priors = cfg.solver, {}
    if prior is not None:  # edges in metres (robust weights unchanged), one prior per member on its report
        information = information / cfg.anchor_std ** 2
        solver = replace(cfg.solver, kernel_delta=cfg.solver.kernel_delta / cfg.anchor_std)
        priors = {"prior_agent": np.arange(len(sel)), "prior_poses": prior.poses[agents],
                  "prior_information": prior.information[agents]}
    graph = PoseGraph(
        agent_poses=poses[agents], agent_fixed=np.zeros(len(sel), dtype=bool),
        landmark_poses=anchors.boxes[:, [0, 1, 6]], landmark_fixed=np.ones(len(anchors), dtype=bool),
        edge_agent=agent_idx, edge_landmark=anchor_idx, measurements=boxes[:, [0, 1, 6]],
        information=information, **priors)
    return solve_pose_graph(graph, solver)


def matched_boxes(anchors: Detections, dets: Detections, pose: np.ndarray, config: AGPGOConfig | None = None) -> int:
    """How many of ``dets`` (an agent's own boxes, its frame) placed at ``pose`` (ego frame) AG-PGO's
    tight re-match pairs one-to-one with ``anchors``: same class, centres within ``rematch_distance``,
    yaws within ``match_yaw``, boxes and anchors of score >= ``min_score`` (``config``'s; default
    :class:`AGPGOConfig`): how much of the agent's view a pose explains."""
    cfg = config if config is not None else AGPGOConfig()
    rows, _ = _match(dets.select(dets.scores >= cfg.min_score), np.asarray(pose, dtype=np.float64),
                     anchors.select(anchors.scores >= cfg.min_score), cfg.rematch_distance, cfg.match_yaw,
                     cfg.yaw_free_labels)
    return int(len(rows))


def _match(dets: Detections, pose: np.ndarray, anchors: Detections, gate: float, yaw_gate: float,
           yaw_free: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one same-class matches (agent box index, anchor index) of ``dets`` projected with ``pose``."""
    if len(dets) == 0 or len(anchors) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    proj = transform_boxes(dets.boxes, pose)
    dist = np.linalg.norm(proj[:, None, :2] - anchors.boxes[None, :, :2], axis=2)
    dyaw = np.abs(wrap_angle(proj[:, None, 6] - anchors.boxes[None, :, 6]))
    same = dets.labels[:, None] == anchors.labels[None, :]
    yaw_ok = (dyaw <= yaw_gate) | np.isin(dets.labels, yaw_free)[:, None]
    ok = same & yaw_ok & (dist <= gate)
    if not ok.any():
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    big = 1e6 + 10.0 * gate
    rows, cols = linear_sum_assignment(np.where(ok, dist, big))
    keep = ok[rows, cols]
    return rows[keep].astype(np.int64), cols[keep].astype(np.int64)


# ---------------------------------------------------------------------------------------------
# CoAlign
# ---------------------------------------------------------------------------------------------


def coalign(ego: Detections, agents: Sequence[tuple[Detections, np.ndarray]],
            config: CoAlignConfig | None = None) -> AlignmentResult:
    """CoAlign's agent-object pose graph over the ego's boxes and every ``(detections, reported pose)``."""
    t0 = time.perf_counter()
    cfg = config if config is not None else CoAlignConfig()
    reported, usable, notes = _reported(agents)
    n = len(agents)
    cov = np.tile(np.eye(3) * UNCORRECTED_VARIANCE, (n, 1, 1))
    corrected = np.zeros(n, dtype=bool)
    n_matches = np.zeros(n, dtype=np.int64)

    def abandon(reason: str, n_landmarks: int = 0, n_edges: int = 0, iterations: int = 0) -> AlignmentResult:
        out_notes = [f"abandoned: {reason}" if u else s for u, s in zip(usable, notes)]
        return _finish(t0, reported, cov, corrected, n_matches, out_notes, iterations, n_landmarks, n_edges, True,
                       reason)

    # owner 0 = ego (identity pose), owner i + 1 = agents[i]
    parts = [(0, ego.select(ego.scores >= cfg.min_score), _IDENTITY)]
    parts += [(i + 1, d.select(d.scores >= cfg.min_score), reported[i]) for i, (d, _) in enumerate(agents) if usable[i]]
    parts = [p for p in parts if len(p[1])]
    if not parts:
        return abandon("no detections")
    owner = np.concatenate([np.full(len(d), o) for o, d, _ in parts])
    local = np.concatenate([d.boxes for _, d, _ in parts])
    labels = np.concatenate([d.labels for _, d, _ in parts])
    world = np.concatenate([transform_boxes(d.boxes, pose) for _, d, pose in parts])

    landmark, n_landmarks = _cluster(world, owner, labels, cfg.cluster_distance)
    keep = landmark >= 0
    owner, local, labels, world, landmark = owner[keep], local[keep], labels[keep], world[keep], landmark[keep]
    # only what is tied to the ego through landmarks can be aligned (else a free gauge or a singular pose)
    owner, local, labels, world, landmark, n_landmarks = _ego_component(owner, local, labels, world, landmark,
                                                                        n_landmarks, n + 1)
    if n_landmarks < cfg.min_landmarks:
        return abandon(f"{n_landmarks} landmarks (< min_landmarks {cfg.min_landmarks})", n_landmarks)
    init, unstable = _landmark_init(world, landmark, labels, n_landmarks, cfg)
    if unstable >= cfg.max_unstable_fraction:
        return abandon(f"{unstable:.0%} of landmarks have unstable yaw (>= {cfg.max_unstable_fraction:.0%})",
                       n_landmarks)
    members = np.unique(owner[owner > 0])  # graph agent slot 0 = ego, then members
    slot = np.zeros(n + 1, dtype=np.int64)
    slot[members] = np.arange(1, len(members) + 1)
    graph = PoseGraph(
        agent_poses=np.vstack([_IDENTITY, reported[members - 1]]),
        agent_fixed=np.r_[True, np.zeros(len(members), dtype=bool)],
        landmark_poses=init, landmark_fixed=np.zeros(n_landmarks, dtype=bool),
        edge_agent=slot[owner], edge_landmark=landmark, measurements=local[:, [0, 1, 6]],
        information=_information(np.ones(len(owner)), labels, cfg.yaw_free_labels),
        axial_edges=np.isin(labels, cfg.axial_labels))
    res = solve_pose_graph(graph, cfg.solver)
    if res.degenerate:
        return abandon(f"degenerate graph: {res.reason}", n_landmarks, graph.n_edges)
    scale = res.variance_factor if res.variance_factor is not None else 1.0
    counts = np.bincount(owner, minlength=n + 1)
    poses = reported.copy()
    for i in members - 1:
        poses[i] = res.agent_poses[slot[i + 1]]
        cov[i] = res.covariance[slot[i + 1]] * scale
        corrected[i] = True
        n_matches[i] = counts[i + 1]
        notes[i] = "corrected"
    for i in range(n):
        if usable[i] and not corrected[i]:
            notes[i] = "not tied to the ego through >= 2 shared landmarks"
    return _finish(t0, poses, cov, corrected, n_matches, notes, res.iterations, n_landmarks, graph.n_edges, False, "")


def _cluster(world: np.ndarray, owner: np.ndarray, labels: np.ndarray, distance: float) -> tuple[np.ndarray, int]:
    """Landmark id per box (-1 dropped): linked groups of boxes, one box per owner, at least two owners."""
    m = len(world)
    dist = np.linalg.norm(world[:, None, :2] - world[None, :, :2], axis=2)
    link = (dist <= distance) & (owner[:, None] != owner[None, :]) & (labels[:, None] == labels[None, :])
    i, j = np.nonzero(np.triu(link, 1))
    _, comp = connected_components(coo_matrix((np.ones(len(i)), (i, j)), shape=(m, m)), directed=False)
    # one box per (group, owner): the one nearest the group's mean centre
    size = np.bincount(comp).astype(np.float64)
    mean = np.stack([np.bincount(comp, weights=world[:, d]) / size for d in (0, 1)], axis=1)
    off = np.linalg.norm(world[:, :2] - mean[comp], axis=1)
    order = np.lexsort((off, owner, comp))
    first = np.ones(m, dtype=bool)
    first[1:] = (comp[order][1:] != comp[order][:-1]) | (owner[order][1:] != owner[order][:-1])
    kept = np.zeros(m, dtype=bool)
    kept[order[first]] = True
    owners_per_group = np.bincount(comp[kept], minlength=len(size))
    kept &= owners_per_group[comp] >= 2
    ids = np.full(len(size), -1, dtype=np.int64)
    good = np.unique(comp[kept])
    ids[good] = np.arange(len(good))
    return np.where(kept, ids[comp], -1), int(len(good))


def _ego_component(owner: np.ndarray, local: np.ndarray, labels: np.ndarray, world: np.ndarray, landmark: np.ndarray,
                   n_landmarks: int, n_owners: int) -> tuple[np.ndarray, ...]:
    """Keep what the ego (owner 0) can align: agents with >= 2 landmarks, landmarks with >= 2 owners, connected
    to the ego; renumber landmarks. (An agent on one landmark is not determined when that box's yaw is not.)"""
    keep = np.ones(len(owner), dtype=bool)
    while True:
        per_landmark = np.bincount(landmark[keep], minlength=n_landmarks)
        per_owner = np.bincount(owner[keep], minlength=n_owners)
        bad = keep & ((per_landmark[landmark] < 2) | ((owner > 0) & (per_owner[owner] < 2)))
        if not bad.any():
            break
        keep &= ~bad
    owner, local, labels, world, landmark = owner[keep], local[keep], labels[keep], world[keep], landmark[keep]
    if len(owner) == 0:
        return owner, local, labels, world, landmark, 0
    size = n_owners + n_landmarks
    adj = coo_matrix((np.ones(len(owner)), (owner, n_owners + landmark)), shape=(size, size))
    _, comp = connected_components(adj, directed=False)
    keep = comp[owner] == comp[0]
    owner, local, labels, world, landmark = owner[keep], local[keep], labels[keep], world[keep], landmark[keep]
    used, landmark = np.unique(landmark, return_inverse=True)
    return owner, local, labels, world, landmark.astype(np.int64), int(len(used))


def _landmark_init(world: np.ndarray, landmark: np.ndarray, labels: np.ndarray, n_landmarks: int,
                   cfg: CoAlignConfig) -> tuple[np.ndarray, float]:
    """Landmark initial poses (mean centre, circular mean yaw) and the fraction with unstable yaw.

    For ``axial_labels`` the mean is of the heading's axis (the circular mean of twice the yaw, halved)
    and the spread is taken modulo pi, so a landmark seen once as ``yaw`` and once as ``yaw + pi`` is stable."""
    count = np.bincount(landmark, minlength=n_landmarks).astype(np.float64)
    x = np.bincount(landmark, weights=world[:, 0], minlength=n_landmarks) / count
    y = np.bincount(landmark, weights=world[:, 1], minlength=n_landmarks) / count
    axial_box = np.isin(labels, cfg.axial_labels)
    factor = np.where(axial_box, 2.0, 1.0)  # boxes of one landmark share its label
    axial = np.zeros(n_landmarks, dtype=bool)
    axial[landmark[axial_box]] = True
    angle = np.arctan2(np.bincount(landmark, weights=np.sin(factor * world[:, 6]), minlength=n_landmarks),
                       np.bincount(landmark, weights=np.cos(factor * world[:, 6]), minlength=n_landmarks))
    yaw = np.where(axial, 0.5 * angle, angle)
    diff = world[:, 6] - yaw[landmark]
    dev = np.where(axial_box, wrap_axial(diff), wrap_angle(diff))
    spread = np.bincount(landmark, weights=dev ** 2, minlength=n_landmarks) / count
    headed = np.zeros(n_landmarks, dtype=bool)
    headed[landmark[~np.isin(labels, cfg.yaw_free_labels)]] = True
    unstable = float(np.mean(spread[headed] > cfg.yaw_var_threshold)) if headed.any() else 0.0
    return np.stack([x, y, wrap_angle(yaw)], axis=1), unstable


# ---------------------------------------------------------------------------------------------
# Shared
# ---------------------------------------------------------------------------------------------


def _information(weight: np.ndarray, labels: np.ndarray, yaw_free: tuple[int, ...]) -> np.ndarray:
    """``weight * I`` per edge with the yaw row and column zeroed for ``yaw_free`` labels."""
    info = np.zeros((len(weight), 3, 3))
    info[:, 0, 0] = info[:, 1, 1] = weight
    info[:, 2, 2] = np.where(np.isin(labels, yaw_free), 0.0, weight)
    return info


def _reported(agents: Sequence[tuple[Detections, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Reported poses ``(n, 3)``, which are usable (finite), and the initial per-agent notes."""
    n = len(agents)
    reported = np.zeros((n, 3))
    for i, (_, pose) in enumerate(agents):
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (3,):
            raise ValueError(f"agent {i}: pose must have shape (3,) as (x, y, yaw); got shape {p.shape}")
        reported[i] = p
    usable = np.all(np.isfinite(reported), axis=1)
    notes = ["" if u else "non-finite reported pose" for u in usable]
    return reported, usable, notes


def _finish(t0: float, poses: np.ndarray, cov: np.ndarray, corrected: np.ndarray, n_matches: np.ndarray,
            notes: list[str], iterations: int, n_landmarks: int, n_edges: int, abandoned: bool,
            reason: str) -> AlignmentResult:
    notes = [s or "not corrected" for s in notes]
    return AlignmentResult(poses=poses, covariance=cov, corrected=corrected, n_matches=n_matches, notes=tuple(notes),
                           iterations=int(iterations), n_landmarks=int(n_landmarks), n_edges=int(n_edges),
                           abandoned=abandoned, reason=reason, time_ms=(time.perf_counter() - t0) * 1e3)
