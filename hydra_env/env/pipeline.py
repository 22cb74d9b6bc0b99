"""The step's fusion pipeline: what happens to one frame's messages once the actions are known.

``HydraParallelEnv.step`` validates the actions, builds a :class:`FusionRequest` (the frame, each
routed collaborator's message key, reported pose and nominal accuracy) and calls
:meth:`FusionPipeline.run`, which runs, in this order:

1. **alignment before stage 1** (:meth:`FusionPipeline._align_before_stage1`): CoAlign of every
   routed agent to the ego's boxes, or (``agpgo_intermediate``) AG-PGO of the INTERMEDIATE agents;
2. **placements of the INTERMEDIATE agents** (:meth:`FusionPipeline._place`): each agent's pose
   filter (:class:`PoseFilters`) steps with its report and correction, then :func:`placement`
   picks the pose its map is warped with;
3. **stage 1** (:meth:`FusionPipeline._stage1`): the ego's map fused with the INTERMEDIATE maps
   (:meth:`CollaborativeModel.fuse <hydra_env.perception.collaborative.CollaborativeModel.fuse>`, or
   the ``EnvConfig.fusion_operator`` plug-in's ``fuse``; cached on the exact poses by the message
   cache), plus their own boxes for
   ``stage1_box_classes`` (:func:`hydra_env.collab.late.with_member_boxes`); the ego's own detector
   when nobody is INTERMEDIATE (:func:`ego_alone`);
4. **AG-PGO of the LATE agents** against stage 1's boxes, held fixed (the paper's anchors);
5. **placements of the LATE agents**, then the DROP agents' filters step with their reports alone
   (a dropped message is not placed, but its sender stays tracked; one lost on its link,
   ``FusionRequest.silent``, brought no report: its filter waits);
6. **stage 2** (:meth:`FusionPipeline._stage2`): the LATE boxes projected with their placements and
   merged with stage 1's by ``stage2_merge``, kept inside ``eval_range``.

The pipeline holds no episode state: the pose filters are the env's (it forgets an agent when it
leaves and all of them at reset) and are passed in. What it computed comes back in one
:class:`FusionOutcome`, pose-graph iterations and per-phase wall times included.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import torch

from hydra_env.collab.alignment import AlignmentResult, ag_pgo, coalign
from hydra_env.collab.late import late_fusion, with_member_boxes
from hydra_env.collab.occupancy import free_space_conflicts
from hydra_env.collab.smoothing import PoseSmoother
from hydra_env.comm.codecs import Codec
from hydra_env.config import EnvConfig
from hydra_env.core.classes import CLASS_NAMES
from hydra_env.core.detections import Detections
from hydra_env.core.ranges import in_range
from hydra_env.data.frame import Frame
from hydra_env.env.attacks import ActiveAttack
from hydra_env.env.messages import Member, MessageCache
from hydra_env.env.suspicion import repose
from hydra_env.env.types import EGO_INDEX, Alignment, Route
from hydra_env.geometry.transforms import se2_compose, se2_relative

__all__ = ["CORRECTION_FLOOR", "REPOSED_STD", "SMOOTHER_STD_FLOOR", "Correction", "FusionOutcome", "FusionPipeline",
           "FusionRequest", "PhaseTimer", "PoseFilters", "Routed", "ego_alone", "fuse_members", "placement"]

CORRECTION_FLOOR = np.diag([1e-4, 1e-4, 1e-6])
"""m^2, m^2, rad^2 added to an aligner's covariance in the filter: a solved pose is never treated as exact."""

SMOOTHER_STD_FLOOR = np.array([0.05, 0.05, np.deg2rad(0.05)])
"""m, m, rad: the floor of a report's std in the filter (an exact claim would freeze it)."""

REPOSED_STD = np.array([0.2, 0.2, np.deg2rad(0.5)])
"""Accuracy (x m, y m, yaw rad) given to a collaborator that ``EnvConfig.pose_check`` re-posed: its
claimed one is not trusted, and AG-PGO's fit of some ten boxes is good to about this much."""

Correction = tuple[np.ndarray, np.ndarray]
"""An aligner's corrected pose (ego frame) of one agent and its ``(3, 3)`` covariance."""


class PhaseTimer:
    """Wall time per named phase (ms), summed over repeated phases: a step's ``timings_ms``."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Add the wall time of the ``with`` body to ``ms[name]``."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + (time.perf_counter() - t0) * 1e3


@dataclass(frozen=True)
class Routed:
    """One routed collaborator as the pipeline sees it this frame."""

    member: Member  # (agent index, model, domain): how the message cache names its message
    reported: np.ndarray  # (3,) its reported pose in the ego frame
    nominal_std: np.ndarray  # (3,) x m, y m, yaw rad: the accuracy its localisation claims (its PoseNoise)
    index: int | None = None  # frame (in the sequence) its message carries, if not the request's: a late message
    codec: Codec | None = None  # the lossy codec its INTERMEDIATE map goes through (None: dense float32)
    attack: ActiveAttack | None = None  # the attack that changes its message (None: honest; env/attacks.py)


@dataclass(frozen=True)
class FusionRequest:
    """Everything the pipeline needs to fuse one frame: the frame and the actions taken on it."""

    sequence: int
    index: int  # frame index in its sequence
    frame: Frame  # objects, agents and true poses (the ego's world pose places the filters)
    ego_domain: str
    routes: dict[str, Route]  # every live collaborator's route, in agent order
    agents: dict[str, Routed]  # the same collaborators (same order): message key, report, accuracy
    alignment: Alignment
    smoothing: bool
    silent: frozenset[str] = frozenset()  # DROP agents whose message was lost on its link: no report either

    def routed(self, route: Route) -> list[str]:
        """The collaborators on ``route``, in agent order."""
        return [a for a, r in self.routes.items() if r == route]

    def index_of(self, agent: str) -> int:
        """The frame (in the sequence) ``agent``'s message carries: the request's unless it is late."""
        index = self.agents[agent].index
        return self.index if index is None else index


@dataclass(frozen=True)
class FusionOutcome:
    """What :meth:`FusionPipeline.run` computed for one frame."""

    stage1: Detections  # ego-frame boxes after stage 1
    final: Detections  # after stage 2, inside eval_range
    used: dict[str, np.ndarray]  # agent -> pose its message was placed with (DROP agents: their report)
    iterations: dict[str, int]  # pose-graph iterations per aligner that ran
    timings_ms: dict[str, float]  # wall time per phase that ran


class PoseFilters:
    """One Kalman pose filter (:class:`~hydra_env.collab.smoothing.PoseSmoother`, world frame) per
    collaborator: the only state fusion keeps across frames. Every routed agent's filter steps once
    per frame whatever the smoothing flag, so that switching smoothing on finds a filter that has
    tracked the agent all along."""

    def __init__(self) -> None:
        self._filters: dict[str, PoseSmoother] = {}
        self._stepped_at: dict[str, float] = {}  # agent -> timestamp (s) of its filter's last step

    def track(self, agent: str, ego_pose: np.ndarray, reported: np.ndarray, reported_std: np.ndarray,
              correction: Correction | None, timestamp: float) -> np.ndarray:
        """Step ``agent``'s filter once with this frame's report (ego frame, nominal ``reported_std``)
        and aligner ``correction`` (ego frame, or None); its world-pose estimate."""
        reported_cov = np.diag(np.maximum(reported_std, SMOOTHER_STD_FLOOR) ** 2)
        world_reported = se2_compose(ego_pose, reported)
        world_corr = None if correction is None else se2_compose(ego_pose, correction[0])
        corr_cov = None if correction is None else _rotate_cov(correction[1], ego_pose[2]) + CORRECTION_FLOOR
        f = self._filters.get(agent)
        if f is None:
            f = self._filters[agent] = PoseSmoother(world_reported, reported_cov)
            estimate = f.pose if world_corr is None else f.step(None, None, world_corr, corr_cov, dt=0.0)
        else:
            dt = max(timestamp - self._stepped_at[agent], 0.0)
            estimate = f.step(world_reported, reported_cov, world_corr, corr_cov, dt=dt)
        self._stepped_at[agent] = timestamp
        return estimate

    def forget(self, agent: str) -> None:
        """Drop ``agent``'s filter (it left)."""
        self._filters.pop(agent, None)
        self._stepped_at.pop(agent, None)

    def clear(self) -> None:
        """Drop every filter (a new episode)."""
        self._filters, self._stepped_at = {}, {}

    def estimates(self) -> dict[str, np.ndarray]:
        """Each tracked agent's current world-pose estimate (copies)."""
        return {a: f.pose.copy() for a, f in self._filters.items()}

    def __contains__(self, agent: object) -> bool:
        return agent in self._filters

    def __len__(self) -> int:
        return len(self._filters)


def placement(ego_pose: np.ndarray, reported: np.ndarray, correction: Correction | None,
              estimate: np.ndarray | None) -> np.ndarray:
    """Where a message goes (ego frame): the filter's world ``estimate`` when smoothing (else pass
    None), else the correction if any, else the reported pose."""
    if estimate is not None:
        return se2_relative(ego_pose, estimate)
    return reported if correction is None else np.asarray(correction[0], dtype=np.float64)


def ego_alone(messages: MessageCache, sequence: int, index: int, domain: str) -> Detections:
    """Stage 1 with no intermediate collaborator: the ego's own detector (its message's boxes).

    Nothing is fused, so the ego decodes its map with the head its detector was trained with, as
    the paper's no-fusion and late-fusion baselines do. (The fused head alone is within +-0.025
    AP@0.5 of it and stage 1 with its own pedestrian boxes never below it, ``docs/benchmarks.md``;
    but the single-agent baselines must be the single agent's detector.)"""
    return messages.ego_message(sequence, index, domain).detections


@torch.no_grad()
def fuse_members(messages: MessageCache, sequence: int, index: int, domain: str, members: Sequence[Member],
                 poses: np.ndarray, indices: Sequence[int] | None = None,
                 codecs: Sequence[Codec | None] | None = None,
                 attacks: Sequence[ActiveAttack | None] | None = None) -> Detections:
    """The ego's collaborative path over its own map of frame ``index`` and ``members``' maps
    (adapted or aligned to its grid; of frames ``indices`` where given, late messages, else of
    ``index``) placed at ``poses`` ``(M, 3)`` (ego frame), through the message cache's stage-1 memo:
    a frame replayed with the same members and exact poses (clean or fixed-bias noise, as when
    training a router) is fused once. ``codecs``: each member's lossy codec, or None (dense);
    ``attacks``: each member's attack, or None (all honest)."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    frames = [index] * len(members) if indices is None else list(indices)
    through = [None] * len(members) if codecs is None else list(codecs)
    lies = [None] * len(members) if attacks is None else list(attacks)

    def fuse() -> Detections:
        ego_features = messages.ego_message(sequence, index, domain).features
        maps = [messages.adapted(sequence, i, a, m, d, c, attack=x)
                for i, (a, m, d), c, x in zip(frames, members, through, lies)]
        return messages.fuser.fuse(ego_features, maps, poses, messages.score_threshold)

    return messages.memoized_stage1(sequence, index, domain, members, poses, fuse,
                                    None if indices is None else tuple(frames), None if codecs is None else tuple(through),
                                    None if attacks is None else tuple(lies))


class FusionPipeline:
    """Stage 1 and stage 2 of a frame with the pose alignment and filters between them (module
    docstring): the env's fusion, over the messages of ``messages`` with the settings of ``config``."""

    def __init__(self, messages: MessageCache, config: EnvConfig) -> None:
        self.messages = messages
        self.config = config

    def run(self, request: FusionRequest, filters: PoseFilters) -> FusionOutcome:
        """Fuse the frame of ``request`` (module docstring, steps 1-6), stepping ``filters``."""
        timer = PhaseTimer()
        inter, late = request.routed(Route.INTERMEDIATE), request.routed(Route.LATE)
        if self.config.pose_check is not None and inter + late:
            with timer.phase("pose_check"):
                request = self._checked_poses(request, inter + late)
        corrections, iterations = self._align_before_stage1(request, inter, late, timer)
        placed = self._place(request, inter, corrections, filters)
        with timer.phase("stage1"):
            stage1 = self._stage1(request, inter, placed)
        if request.alignment == Alignment.AG_PGO and late:  # after stage 1: its boxes anchor the late agents
            with timer.phase("ag_pgo"):
                res = self._align_to(stage1, request, late)
                corrections.update(_corrections(late, res))
                iterations["ag_pgo"] = res.iterations
        placed.update(self._place(request, late, corrections, filters))
        for a in request.routed(Route.DROP):  # no message placed, but their filters keep tracking
            if a not in request.silent:
                self._track(request, a, None, filters)
        with timer.phase("stage2"):
            final = self._stage2(request, stage1, late, placed)
        used = {a: placed.get(a, routed.reported) for a, routed in request.agents.items()}
        return FusionOutcome(stage1, final, used, iterations, timer.ms)

    # -- alignment --------------------------------------------------------------------------
    def _align_before_stage1(self, request: FusionRequest, inter: list[str], late: list[str],
                             timer: PhaseTimer) -> tuple[dict[str, Correction], dict[str, int]]:
        """Corrections found before stage 1 and the iterations they took: CoAlign of every routed
        agent to the ego's boxes (it serves both branches), or AG-PGO of the INTERMEDIATE agents
        against the ego's own detector (``agpgo_intermediate``, an extension)."""
        if request.alignment == Alignment.COALIGN and inter + late:
            with timer.phase("coalign"):
                members = inter + late
                ego_boxes = self.messages.ego_message(request.sequence, request.index, request.ego_domain).detections
                res = coalign(ego_boxes, self._own_boxes(request, members))
                return _corrections(members, res), {"coalign": res.iterations}
        if request.alignment == Alignment.AG_PGO and inter and self.config.agpgo_intermediate:
            with timer.phase("ag_pgo_intermediate"):
                anchors = ego_alone(self.messages, request.sequence, request.index, request.ego_domain)
                res = self._align_to(anchors, request, inter)
                return _corrections(inter, res), {"ag_pgo_intermediate": res.iterations}
        return {}, {}

    def _checked_poses(self, request: FusionRequest, agents: list[str]) -> FusionRequest:
        """``request`` with every collaborator whose boxes contradict its report by more than
        ``pose_check`` (``EnvConfig.pose_check``), and that they fit better there, placed where its boxes
        say, at :data:`REPOSED_STD` (:func:`hydra_env.env.suspicion.repose`)."""
        limit = float(self.config.pose_check)
        anchors = ego_alone(self.messages, request.sequence, request.index, request.ego_domain)
        agents_out = dict(request.agents)
        for a in agents:
            routed = request.agents[a]
            pose = repose(anchors, self._boxes(request, a), routed.reported, limit)
            if pose is not None:
                agents_out[a] = replace(routed, reported=pose, nominal_std=REPOSED_STD.copy())
        return replace(request, agents=agents_out)

    def _own_boxes(self, request: FusionRequest, agents: list[str]) -> list[tuple[Detections, np.ndarray]]:
        """Each agent's own boxes (its frame) with its reported pose: what the aligners place."""
        return [(self._boxes(request, a), request.agents[a].reported) for a in agents]

    def _align_to(self, anchors: Detections, request: FusionRequest, agents: list[str]) -> AlignmentResult:
        """AG-PGO of ``agents``' own boxes at their reported poses against fixed ego-frame ``anchors``
        (with each agent's nominal-accuracy prior when ``agpgo_prior``)."""
        prior = np.array([request.agents[a].nominal_std for a in agents]) if self.config.agpgo_prior else None
        return ag_pgo(anchors, self._own_boxes(request, agents), prior_std=prior)

    # -- placements -------------------------------------------------------------------------
    def _track(self, request: FusionRequest, agent: str, correction: Correction | None,
               filters: PoseFilters) -> np.ndarray:
        """Step ``agent``'s filter with this frame's report and ``correction``; its world estimate."""
        routed = request.agents[agent]
        stamp = request.frame.timestamp if routed.index is None else self.messages.frame(request.sequence,
                                                                                         routed.index).timestamp
        return filters.track(agent, request.frame.agent_poses[EGO_INDEX], routed.reported, routed.nominal_std,
                             correction, float(stamp))

    def _place(self, request: FusionRequest, agents: list[str], corrections: dict[str, Correction],
               filters: PoseFilters) -> dict[str, np.ndarray]:
        """Each agent's filter steps, then :func:`placement` gives the pose (ego frame) of its message."""
        ego_pose = request.frame.agent_poses[EGO_INDEX]
        placed = {}
        for a in agents:
            estimate = self._track(request, a, corrections.get(a), filters)
            placed[a] = placement(ego_pose, request.agents[a].reported, corrections.get(a),
                                  estimate if request.smoothing else None)
        return placed

    # -- stages -----------------------------------------------------------------------------
    def _boxes(self, request: FusionRequest, agent: str) -> Detections:
        """``agent``'s own boxes (its base frame) of the frame its message carries, from its cached message."""
        routed = request.agents[agent]
        return self.messages.message(request.sequence, request.index_of(agent), *routed.member,
                                     attack=routed.attack).detections

    def _stage1(self, request: FusionRequest, inter: list[str], placed: dict[str, np.ndarray]) -> Detections:
        """The ego's map fused with the INTERMEDIATE agents' maps at their placements (without any,
        the ego's own detector); for ``stage1_box_classes`` also their own boxes."""
        s, t, domain = request.sequence, request.index, request.ego_domain
        ego = ego_alone(self.messages, s, t, domain)
        if not inter:
            return ego
        members = [request.agents[a].member for a in inter]
        late_ones = any(request.agents[a].index is not None for a in inter)
        lossy = any(request.agents[a].codec is not None for a in inter)
        lying = any(request.agents[a].attack is not None for a in inter)
        fused = fuse_members(self.messages, s, t, domain, members, np.array([placed[a] for a in inter]),
                             [request.index_of(a) for a in inter] if late_ones else None,
                             [request.agents[a].codec for a in inter] if lossy else None,
                             [request.agents[a].attack for a in inter] if lying else None)
        cfg = self.config
        if not cfg.stage1_box_classes:
            return fused
        boxes = [(self._boxes(request, a), placed[a]) for a in inter]
        labels = [CLASS_NAMES.index(n) for n in cfg.stage1_box_classes]
        return with_member_boxes(fused, ego, boxes, labels, cfg.late_score_threshold, cfg.nms_iou, cfg.stage1_box_merge)

    def _stage2(self, request: FusionRequest, stage1: Detections, late: list[str],
                placed: dict[str, np.ndarray]) -> Detections:
        """The LATE agents' boxes at their placements merged with stage 1's, kept in ``eval_range``."""
        cfg = self.config
        late_msgs = [(self._boxes(request, a), placed[a]) for a in late]
        final = late_fusion(stage1, late_msgs, cfg.late_score_threshold, cfg.nms_iou, cfg.stage2_merge)
        final = final.select(in_range(final.boxes, cfg.eval_range))
        if cfg.occupancy_filter is None:
            return final
        evidence = self.messages.ray_evidence(request.sequence, request.index, request.ego_domain, cfg.eval_range)
        return final.select(~free_space_conflicts(final.boxes, evidence, cfg.occupancy_filter, cfg.eval_range))


def _corrections(agents: list[str], result: AlignmentResult) -> dict[str, Correction]:
    """The agents an aligner corrected, with their corrected pose and covariance."""
    return {a: (result.poses[i], result.covariance[i]) for i, a in enumerate(agents) if result.corrected[i]}


def _rotate_cov(cov: np.ndarray, yaw: float) -> np.ndarray:
    """An ego-frame pose covariance expressed in the world frame (rotate its x, y block by ``yaw``)."""
    c, s_ = np.cos(yaw), np.sin(yaw)
    r = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    return r @ np.asarray(cov, dtype=np.float64) @ r.T
