"""Compact per-slot features of collaborator observations, for learned routers.

A router network cannot digest 2 x 100 padded boxes per agent cheaply, so each collaborator's
observation is summarised in :data:`SLOT_FEATURES` (every value in [0, 1]): counts and mean
scores of its own boxes and of the ego's local decoding of its map, and how well the two agree
(one-to-one Hungarian matching on BEV IoU, as HyDRA's classifier matches them, but reported as
raw statistics: the router has to learn its own decision rule, it is not handed HyDRA's Soft-AP),
its distance, the architecture it claims, and how long it has been in its slot. Everything comes
from observations: nothing privileged.

Under links that cost (an env with ``EnvConfig.observe_route_bytes``, issue 29) the view also
carries each slot's route sizes, log-scaled (:func:`route_size_features`, key ``route_kbit``), and
each slot's route bits come from the collaborator's own ``action_mask`` (what the receive budget
cannot carry); an env without them builds today's observation exactly.

An opt-in view (``features="relative"``, :data:`RELATIVE_FEATURES`, issue 30) adds what the slot
features lack and a per-frame oracle exploits: how the collaborator's boxes, placed in the ego frame
with the pose it *reports*, sit against the ego's own boxes. Matched one-to-one on centre distance
(gate :data:`RELATIVE_GATE_M`), that gives the share of the ego's boxes it also sees (view overlap),
the share and mean score of its boxes the ego lacks (what it adds, or its false positives), and the
systematic offset and spread of the matched centres: under pose noise, the offset is an estimate of
this frame's pose error (AG-PGO corrects a LATE agent's pose; an INTERMEDIATE map keeps it). Still
observation only: reported poses and boxes, no truth. The default view (``"basic"``) is today's.

The ``"guard"`` view (:data:`GUARD_FEATURES`, issue 31) adds, after the relative columns, the
evidence the defenses read that a collaborator lies (:mod:`hydra_env.env.suspicion`): the ego's
free-space score of its boxes (needs ``EnvConfig.observe_ray_evidence``) and how far AG-PGO without
the prior moves its reported pose.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.optimize import linear_sum_assignment

from hydra_env.env.slots import SlotState
from hydra_env.env.suspicion import free_space_score, pose_correction
from hydra_env.env.types import Alignment, Route
from hydra_env.geometry.iou import bev_iou
from hydra_env.geometry.transforms import transform_boxes
from hydra_env.perception.types import ARCHITECTURES

__all__ = ["AGE_SCALE", "EGO_FEATURES", "FEATURE_SETS", "FREE_SPACE_SCALE", "GUARD_FEATURES", "KBIT_DECADES", "MATCH_IOU", "OFFSET_SCALE_M", "OFFSET_MIN_SCORE",
           "POSE_SHIFT_SCALE_M", "POSE_TURN_SCALE_DEG", "RELATIVE_FEATURES", "RELATIVE_GATE_M", "SLOT_FEATURES",
           "RouterObservation", "ego_features", "guard_features", "relative_features",
           "route_size_features", "slot_features"]

SLOT_FEATURES: tuple[str, ...] = (
    "active", "fresh", "age", "own_count", "local_count", "own_mean_score", "local_mean_score",
    "agreement_recall", "agreement_precision", "matched_iou", "score_gap", "distance",
    *(f"arch_{a}" for a in ARCHITECTURES),
)
"""Names of the per-slot feature columns (an empty slot is all zeros)."""

RELATIVE_FEATURES: tuple[str, ...] = (
    "view_overlap", "novel_fraction", "novel_mean_score", "pose_offset", "offset_spread",
)
"""Names of the opt-in ego-relative columns (:func:`relative_features`), after :data:`SLOT_FEATURES`."""

GUARD_FEATURES: tuple[str, ...] = ("free_space", "pose_shift", "pose_turn")
"""Names of the opt-in lie-evidence columns (:func:`guard_features`), after :data:`RELATIVE_FEATURES`."""

FEATURE_SETS: dict[str, tuple[str, ...]] = {"basic": SLOT_FEATURES, "relative": (*SLOT_FEATURES, *RELATIVE_FEATURES),
                                            "guard": (*SLOT_FEATURES, *RELATIVE_FEATURES, *GUARD_FEATURES)}
"""The per-slot column sets a :class:`RouterObservation` can build, by name (``"basic"``: today's)."""

FREE_SPACE_SCALE = 300.0
"""Ray passes per 0.5 m cell that map ``free_space`` to 1: honest boxes scored <= 83 on held-out world
9101, spoofed ghosts 224-343 (``docs/attacks.md``)."""

POSE_SHIFT_SCALE_M = 3.0
"""Metres of AG-PGO correction that map ``pose_shift`` to 1 (honest: <= 1.03 m at sigma 0.4; the
issue-31 pose liar: 2.6-3.5 m)."""

POSE_TURN_SCALE_DEG = 6.0
"""Degrees of AG-PGO correction that map ``pose_turn`` to 1 (honest: <= 1.2; the pose liar: 3.7-5.6)."""

EGO_FEATURES: tuple[str, ...] = ("ego_count", "present_fraction")
"""Names of the ego feature entries."""

AGE_SCALE = 50
"""Frames (5 s) that map a slot's age to 1: a fixed scale, so a router trained on one episode
length reads ages the same way on another."""

KBIT_DECADES = 5.0
"""Decades of kbit that :func:`route_size_features` maps to [0, 1]: 1 kbit to 100 Mbit (a box message
is about 10-30 kbit, the dense map 29.5 Mbit)."""

MATCH_IOU = 0.3
"""BEV IoU at which a local-decoding box counts as reproducing one of the agent's own boxes."""


RELATIVE_GATE_M = 2.0
"""Centre distance (metres) within which a collaborator's box, in the ego frame, matches an ego box:
wide enough for sigma 0.4 m pose noise plus detector error, narrow against neighbouring cars."""

OFFSET_MIN_SCORE = 0.5
"""Both boxes of a matched pair must score at least this to enter ``pose_offset`` / ``offset_spread``:
on a sigma 0.4 world the confident pairs' mean offset tracks the true translation error far better
(correlation 0.86 over 135 agent-frames) than all pairs' (0.70), whose low-score boxes are noisy."""

OFFSET_SCALE_M = 2.0
"""Metres of centre offset that map ``pose_offset`` and ``offset_spread`` to 1 (the gate)."""


def _boxes(obs: Mapping[str, Any], prefix: str) -> tuple[np.ndarray, np.ndarray]:
    mask = np.asarray(obs[f"{prefix}_mask"], dtype=bool)
    rows = np.asarray(obs[prefix], dtype=np.float64)[mask]
    return rows[:, :7], rows[:, 7]


def slot_features(obs: Mapping[str, Any], *, fresh: bool, age: int, max_boxes: int, comm_range: float) -> np.ndarray:
    """The :data:`SLOT_FEATURES` vector (float32) of one live collaborator's observation."""
    own, own_s = _boxes(obs, "detections")
    loc, loc_s = _boxes(obs, "local_detections")
    matched, iou_mean, gap = 0, 0.0, 0.0
    if len(own) and len(loc):
        iou = bev_iou(loc, own)
        rows, cols = linear_sum_assignment(iou, maximize=True)
        ok = iou[rows, cols] >= MATCH_IOU
        matched = int(ok.sum())
        if matched:
            iou_mean = float(iou[rows[ok], cols[ok]].mean())
            gap = float(np.abs(loc_s[rows[ok]] - own_s[cols[ok]]).mean())
    pose = np.asarray(obs["pose"], dtype=np.float64)
    arch = np.zeros(len(ARCHITECTURES))
    arch[int(obs["architecture"])] = 1.0
    f = np.array([
        1.0, float(fresh), min(age / AGE_SCALE, 1.0),
        len(own) / max_boxes, len(loc) / max_boxes,
        own_s.mean() if len(own) else 0.0, loc_s.mean() if len(loc) else 0.0,
        matched / len(own) if len(own) else 0.0, matched / len(loc) if len(loc) else 0.0,
        iou_mean, gap, min(float(np.hypot(pose[0], pose[1])) / comm_range, 1.0), *arch,
    ])
    return np.clip(f, 0.0, 1.0).astype(np.float32)


def relative_features(obs: Mapping[str, Any], ego_obs: Mapping[str, Any]) -> np.ndarray:
    """The :data:`RELATIVE_FEATURES` vector (float32, each in [0, 1]) of one live collaborator: its
    boxes placed in the ego frame by its reported ``pose`` and matched one-to-one (Hungarian on centre
    distance, pairs farther than :data:`RELATIVE_GATE_M` unmatched) to the ego's own ``detections``.

    ``view_overlap`` matched / ego boxes; ``novel_fraction`` unmatched / its boxes and
    ``novel_mean_score`` their mean score; ``pose_offset`` the norm of the mean matched centre offset
    and ``offset_spread`` the mean distance of the offsets from that mean, over :data:`OFFSET_SCALE_M`,
    both over the matched pairs whose two scores reach :data:`OFFSET_MIN_SCORE` (0 when none do).
    """
    own, own_s = _boxes(obs, "detections")
    ego, ego_s = _boxes(ego_obs, "detections")
    if not len(own):
        return np.zeros(len(RELATIVE_FEATURES), dtype=np.float32)
    placed = transform_boxes(own, np.asarray(obs["pose"], dtype=np.float64))
    novel = np.ones(len(own), dtype=bool)
    overlap = offset = spread = 0.0
    if len(ego):
        delta = placed[:, None, :2] - ego[None, :, :2]  # (own, ego, 2)
        dist = np.hypot(delta[..., 0], delta[..., 1])
        rows, cols = linear_sum_assignment(np.where(dist <= RELATIVE_GATE_M, dist, 1e6))  # gated pairs first
        ok = dist[rows, cols] <= RELATIVE_GATE_M
        rows, cols = rows[ok], cols[ok]
        if len(rows):
            novel[rows] = False
            overlap = len(rows) / len(ego)
            sure = (own_s[rows] >= OFFSET_MIN_SCORE) & (ego_s[cols] >= OFFSET_MIN_SCORE)
            if sure.any():
                d = delta[rows[sure], cols[sure]]
                mean = d.mean(axis=0)
                offset = float(np.hypot(*mean)) / OFFSET_SCALE_M
                spread = float(np.hypot(*(d - mean).T).mean()) / OFFSET_SCALE_M
    f = np.array([overlap, novel.mean(), own_s[novel].mean() if novel.any() else 0.0, offset, spread])
    return np.clip(f, 0.0, 1.0).astype(np.float32)


def guard_features(obs: Mapping[str, Any], ego_obs: Mapping[str, Any]) -> np.ndarray:
    """The :data:`GUARD_FEATURES` vector (float32, each in [0, 1]) of one live collaborator: its
    :func:`~hydra_env.env.suspicion.free_space_score` over :data:`FREE_SPACE_SCALE` and its AG-PGO
    :func:`~hydra_env.env.suspicion.pose_correction` over :data:`POSE_SHIFT_SCALE_M` /
    :data:`POSE_TURN_SCALE_DEG` (0 and 0 when too few boxes match to align)."""
    correction = pose_correction(obs, ego_obs) or (0.0, 0.0)
    f = np.array([free_space_score(obs, ego_obs) / FREE_SPACE_SCALE, correction[0] / POSE_SHIFT_SCALE_M,
                  correction[1] / POSE_TURN_SCALE_DEG])
    return np.clip(f, 0.0, 1.0).astype(np.float32)


def route_size_features(route_bytes: Any) -> np.ndarray:
    """Each route's message size as ``log10(1 + kbit) / KBIT_DECADES`` in [0, 1] (float32): sizes span
    four decades, so a log scale keeps a box message and a sparse map apart."""
    kbit = np.asarray(route_bytes, dtype=np.float64) * 8 / 1e3
    return np.clip(np.log10(1.0 + np.maximum(kbit, 0.0)) / KBIT_DECADES, 0.0, 1.0).astype(np.float32)


def ego_features(ego_obs: Mapping[str, Any], *, present: int, slots: int, max_boxes: int) -> np.ndarray:
    """The :data:`EGO_FEATURES` vector (float32): the ego's box count and the slot occupancy."""
    n = int(np.asarray(ego_obs["detections_mask"]).sum())
    f = np.array([n / max_boxes, present / slots])
    return np.clip(f, 0.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class RouterObservation:
    """The central router's ``Dict`` observation: space and construction, shared by the Gymnasium
    view (training) and :class:`policies.learned_router.LearnedRouter` (acting on the plain env).

    ``slots`` ``(slots, len(SLOT_FEATURES))``, ``present`` ``MultiBinary(slots)``, ``ego``
    ``(len(EGO_FEATURES),)`` and ``action_mask`` ``MultiBinary(routes * slots + 3)``: ``routes``
    bits per slot (only DROP for an empty slot; else the collaborator's own mask), then the three
    alignment choices. With ``route_bytes``, ``route_kbit`` ``(slots, routes)``: each slot's route
    sizes (:func:`route_size_features`; zeros for an empty slot). ``features`` names the slot
    columns (:data:`FEATURE_SETS`): ``"basic"`` today's, ``"relative"`` with the ego-relative ones,
    ``"guard"`` with those and the lie evidence (an env with ``observe_ray_evidence``).
    """

    slots: int
    max_boxes: int
    comm_range: float
    routes: int = len(Route)
    route_bytes: bool = False
    features: str = "basic"

    def __post_init__(self) -> None:
        if self.features not in FEATURE_SETS:
            raise ValueError(f"RouterObservation: features must be one of {sorted(FEATURE_SETS)}; got {self.features!r}")

    @classmethod
    def for_env(cls, env: Any, slots: int, features: str = "basic") -> RouterObservation:
        """Constants from a :class:`~hydra_env.env.parallel_env.HydraParallelEnv`'s config and spaces."""
        routes = len(Route) + len(env.config.feature_codecs)
        if features == "guard" and not env.config.observe_ray_evidence:
            raise ValueError("RouterObservation: features='guard' reads the ego's ray evidence; build the env with "
                             "EnvConfig(observe_ray_evidence=True)")
        return cls(slots, env.config.max_boxes, float(env.config.comm_range), routes, bool(env.config.observe_route_bytes),
                   features)

    @property
    def slot_columns(self) -> tuple[str, ...]:
        """Names of the ``slots`` table's columns."""
        return FEATURE_SETS[self.features]

    def _mask_size(self) -> int:
        """Length of ``action_mask``: the routes of every slot, then the alignments."""
        return self.routes * self.slots + len(Alignment)

    def space(self) -> spaces.Dict:
        """The ``Dict`` space of :meth:`build`'s observations."""
        keys: dict[str, spaces.Space] = {
            "slots": spaces.Box(0.0, 1.0, (self.slots, len(self.slot_columns)), np.float32),
            "present": spaces.MultiBinary(self.slots),
            "ego": spaces.Box(0.0, 1.0, (len(EGO_FEATURES),), np.float32),
            "action_mask": spaces.MultiBinary(self._mask_size()),
        }
        if self.route_bytes:
            keys["route_kbit"] = spaces.Box(0.0, 1.0, (self.slots, self.routes), np.float32)
        return spaces.Dict(keys)

    def build(self, ego_obs: Mapping[str, Any], collaborators: Mapping[str, Mapping[str, Any]],
              state: SlotState) -> dict[str, np.ndarray]:
        """The observation of one frame: ``collaborators`` maps live ids to their observations."""
        table = np.zeros((self.slots, len(self.slot_columns)), dtype=np.float32)
        relative = self.features in ("relative", "guard")
        guard = self.features == "guard"
        n_rel = len(SLOT_FEATURES) + len(RELATIVE_FEATURES)
        present = np.zeros(self.slots, dtype=np.int8)
        mask = np.ones(self._mask_size(), dtype=np.int8)
        sizes = np.zeros((self.slots, self.routes), dtype=np.float32)
        routes = self.routes
        for i, agent in enumerate(state.occupants):
            if agent is None:
                mask[routes * i + 1:routes * (i + 1)] = 0  # an empty slot: only DROP
                continue
            obs = collaborators[agent]
            table[i, :len(SLOT_FEATURES)] = slot_features(obs, fresh=state.fresh[i], age=state.age[i],
                                                          max_boxes=self.max_boxes, comm_range=self.comm_range)
            if relative:
                table[i, len(SLOT_FEATURES):n_rel] = relative_features(obs, ego_obs)
            if guard:
                table[i, n_rel:] = guard_features(obs, ego_obs)
            present[i] = 1
            if "action_mask" in obs:  # the env's own route mask (a receive budget masks routes)
                mask[routes * i:routes * (i + 1)] = self._slot_mask(obs["action_mask"])
            if self.route_bytes:
                sizes[i] = route_size_features(obs["route_bytes"])
        ego = ego_features(ego_obs, present=int(present.sum()), slots=self.slots, max_boxes=self.max_boxes)
        out = {"slots": table, "present": present, "ego": ego, "action_mask": mask}
        if self.route_bytes:
            out["route_kbit"] = sizes
        return out

    def _slot_mask(self, env_mask: Any) -> np.ndarray:
        """A collaborator's route mask of this view's length (DROP always allowed)."""
        m = np.asarray(env_mask, dtype=np.int8).reshape(-1)
        if m.shape != (self.routes,):
            raise ValueError(f"RouterObservation: a collaborator's action_mask has {m.size} routes; this view has "
                             f"{self.routes} (built for another env: RouterObservation.for_env)")
        m = m.copy()
        m[int(Route.DROP)] = 1
        return m
