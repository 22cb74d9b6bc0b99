"""Evidence in the observations that a collaborator lies: what the defenses and a router's view read.

Two observation-only statistics of one collaborator against the ego (issue 31), shared by the
defenses of ``policies/defenses.py`` and the ``"guard"`` router view
(:mod:`hydra_env.env.router_features`):

* :func:`free_space_score`: CAD's occupancy consistency (Zhang et al., USENIX Security 2024) on the
  ego's own rays (``EnvConfig.observe_ray_evidence``): how clearly the ego saw free space where the
  collaborator claims an object;
* :func:`pose_correction`: how far the paper's AG-PGO, without the prior (the claimed accuracy is
  not trusted), moves the reported pose to fit the collaborator's boxes to the ego's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from hydra_env.collab.alignment import AGPGOConfig, ag_pgo, matched_boxes
from hydra_env.collab.occupancy import EVIDENCE_CELL, pass_density
from hydra_env.core.detections import Detections
from hydra_env.env.spaces import unpack_boxes, unpack_detections
from hydra_env.geometry.transforms import se2_relative, transform_boxes

__all__ = ["POSE_CHECK", "checked_pose", "free_space_score", "pose_correction", "repose"]

POSE_CHECK = AGPGOConfig(match_distance=6.0, rematch_distance=1.5, rounds=3)
"""AG-PGO for the check: a first gate wide enough for a lie of metres, then the fine rounds."""


def free_space_score(observation: Mapping[str, Any], ego_observation: Mapping[str, Any],
                     min_score: float = 0.3) -> float:
    """The strongest evidence against a collaborator's boxes: over its boxes of score >= ``min_score``,
    placed at its reported pose, that no point of the ego hit, the most ray passes per 0.5 m cell of
    footprint (0.0 if none): how clearly the ego saw free space where it claims an object."""
    if "ray_passes" not in ego_observation:
        raise ValueError("free_space_score reads the ego's ray evidence: build the env with "
                         "EnvConfig(observe_ray_evidence=True)")
    boxes, scores = unpack_boxes("detections", observation)
    placed = transform_boxes(boxes[scores >= min_score], np.asarray(observation["pose"], dtype=np.float64))
    passes = np.asarray(ego_observation["ray_passes"])
    extent = passes.shape[0] * EVIDENCE_CELL / 2
    density, hits = pass_density(placed, (passes, np.asarray(ego_observation["ray_hits"])), EVIDENCE_CELL, extent)
    unhit = density[hits == 0]
    return float(unhit.max()) if len(unhit) else 0.0


def checked_pose(anchors: Detections, own: Detections, reported: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """The pose at which the paper's AG-PGO (no prior, :data:`POSE_CHECK`) fits a collaborator's own
    boxes ``own`` (its frame) to the ego-frame ``anchors``, starting from ``reported`` (ego frame),
    and the shift (metres) and turn (degrees) from the report; None when too few boxes match."""
    reported = np.asarray(reported, dtype=np.float64)
    res = ag_pgo(anchors, [(own, reported)], POSE_CHECK)
    if not bool(res.corrected[0]):
        return None
    d = se2_relative(reported, res.poses[0])
    return np.asarray(res.poses[0], dtype=np.float64), float(np.hypot(d[0], d[1])), float(abs(np.rad2deg(d[2])))


def repose(anchors: Detections, own: Detections, reported: np.ndarray, limit: float) -> np.ndarray | None:
    """Where ``EnvConfig.pose_check`` fuses a collaborator instead of its ``reported`` pose (ego frame),
    or None to keep the report: the :func:`checked_pose` fit of its boxes ``own`` to the ego's
    ``anchors`` when it moves the report by more than ``limit`` metres or ``2 limit`` degrees **and**
    pairs more of its boxes with anchors than the report does (:func:`matched_boxes`, the fine
    re-match gate). The second test keeps an honest agent whose boxes already fit where it says:
    a wide first gate can pull it onto the wrong anchors, a fit that explains no more of its view."""
    reported = np.asarray(reported, dtype=np.float64)
    checked = checked_pose(anchors, own, reported)
    if checked is None or not (checked[1] > limit or checked[2] > 2.0 * limit):
        return None
    if matched_boxes(anchors, own, checked[0], POSE_CHECK) <= matched_boxes(anchors, own, reported, POSE_CHECK):
        return None
    return checked[0]


def pose_correction(observation: Mapping[str, Any], ego_observation: Mapping[str, Any]) -> tuple[float, float] | None:
    """``(metres, degrees)`` by which the paper's AG-PGO (no prior) moves a collaborator's reported pose
    to fit its boxes to the ego's own (:func:`checked_pose` on the observations); None when too few
    boxes match to align."""
    checked = checked_pose(unpack_detections("detections", ego_observation), unpack_detections("detections", observation),
                           np.asarray(observation["pose"], dtype=np.float64))
    return None if checked is None else (checked[1], checked[2])
