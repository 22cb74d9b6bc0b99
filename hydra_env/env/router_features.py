"""Compact per-slot features of collaborator observations, for learned routers.

A router network cannot digest 2 x 100 padded boxes per agent cheaply, so each collaborator's
observation is summarised in :data:`SLOT_FEATURES` (every value in [0, 1]): counts and mean
scores of its own boxes and of the ego's local decoding of its map, and how well the two agree
(one-to-one Hungarian matching on BEV IoU, as HyDRA's classifier matches them, but reported as
raw statistics: the router has to learn its own decision rule, it is not handed HyDRA's Soft-AP),
its distance, the architecture it claims, and how long it has been in its slot. Everything comes
from observations: nothing privileged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.optimize import linear_sum_assignment

from hydra_env.env.slots import SlotState
from hydra_env.env.types import Alignment, Route
from hydra_env.geometry.iou import bev_iou
from hydra_env.perception.types import ARCHITECTURES

__all__ = ["AGE_SCALE", "EGO_FEATURES", "MATCH_IOU", "SLOT_FEATURES", "RouterObservation", "ego_features",
           "slot_features"]

SLOT_FEATURES: tuple[str, ...] = (
    "active", "fresh", "age", "own_count", "local_count", "own_mean_score", "local_mean_score",
    "agreement_recall", "agreement_precision", "matched_iou", "score_gap", "distance",
    *(f"arch_{a}" for a in ARCHITECTURES),
)
"""Names of the per-slot feature columns (an empty slot is all zeros)."""

EGO_FEATURES: tuple[str, ...] = ("ego_count", "present_fraction")
"""Names of the ego feature entries."""

AGE_SCALE = 50
"""Frames (5 s) that map a slot's age to 1: a fixed scale, so a router trained on one episode
length reads ages the same way on another."""

MATCH_IOU = 0.3
"""BEV IoU at which a local-decoding box counts as reproducing one of the agent's own boxes."""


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
    ``(len(EGO_FEATURES),)`` and ``action_mask`` ``MultiBinary(3 * slots + 3)``: three route bits
    per slot (only DROP for an empty slot), then the three alignment choices.
    """

    slots: int
    max_boxes: int
    comm_range: float

    @classmethod
    def for_env(cls, env: Any, slots: int) -> RouterObservation:
        """Constants from a :class:`~hydra_env.env.parallel_env.HydraParallelEnv`'s config."""
        return cls(slots, env.config.max_boxes, float(env.config.comm_range))

    def _mask_size(self) -> int:
        """Length of ``action_mask``: the routes of every slot, then the alignments."""
        return len(Route) * self.slots + len(Alignment)

    def space(self) -> spaces.Dict:
        """The ``Dict`` space of :meth:`build`'s observations."""
        return spaces.Dict({
            "slots": spaces.Box(0.0, 1.0, (self.slots, len(SLOT_FEATURES)), np.float32),
            "present": spaces.MultiBinary(self.slots),
            "ego": spaces.Box(0.0, 1.0, (len(EGO_FEATURES),), np.float32),
            "action_mask": spaces.MultiBinary(self._mask_size()),
        })

    def build(self, ego_obs: Mapping[str, Any], collaborators: Mapping[str, Mapping[str, Any]],
              state: SlotState) -> dict[str, np.ndarray]:
        """The observation of one frame: ``collaborators`` maps live ids to their observations."""
        table = np.zeros((self.slots, len(SLOT_FEATURES)), dtype=np.float32)
        present = np.zeros(self.slots, dtype=np.int8)
        mask = np.ones(self._mask_size(), dtype=np.int8)
        routes = len(Route)
        for i, agent in enumerate(state.occupants):
            if agent is None:
                mask[routes * i + 1:routes * (i + 1)] = 0  # an empty slot: only DROP
                continue
            table[i] = slot_features(collaborators[agent], fresh=state.fresh[i], age=state.age[i],
                                     max_boxes=self.max_boxes, comm_range=self.comm_range)
            present[i] = 1
        ego = ego_features(ego_obs, present=int(present.sum()), slots=self.slots, max_boxes=self.max_boxes)
        return {"slots": table, "present": present, "ego": ego, "action_mask": mask}
