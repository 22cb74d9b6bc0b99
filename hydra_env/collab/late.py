"""Late fusion (OpenCOOD post-processing): project agents' boxes into the ego frame, rotated NMS.

Per agent a score threshold, boxes mapped with ``T_ego<-agent``, everything stacked with the
boxes already in the ego frame, then greedy class-agnostic rotated NMS at IoU 0.15; kept boxes are
not averaged. OpenCOOD's 6 m size filter is not applied (it would delete every truck). Other
merging operators (anchor preference, per-source calibration, weighted box fusion) are in
:mod:`hydra_env.collab.merge`, chosen by ``merge``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hydra_env.collab.merge import merge_detections
from hydra_env.geometry.transforms import transform_boxes
from hydra_env.perception.types import Detections

__all__ = ["late_fusion", "project_detections"]


def project_detections(detections: Detections, pose: np.ndarray) -> Detections:
    """``detections`` of an agent mapped into the ego frame by its pose ``(x, y, yaw)`` there."""
    if len(detections) == 0:
        return detections
    return Detections(transform_boxes(detections.boxes, np.asarray(pose, dtype=np.float64)),
                      detections.scores, detections.labels)


def late_fusion(base: Detections, others: Sequence[tuple[Detections, np.ndarray]], score_threshold: float = 0.2,
                nms_iou: float = 0.15, merge: str = "nms") -> Detections:
    """``base`` (already in the ego frame, e.g. stage-1 boxes) plus each ``(detections, pose)`` of
    ``others`` above ``score_threshold`` projected with ``pose``, merged at class-agnostic rotated
    IoU ``nms_iou`` by ``merge`` (default ``"nms"``: greedy NMS; the others are listed in
    :data:`hydra_env.collab.merge.MERGE_OPERATORS`); returned highest score first."""
    sources = [project_detections(dets.select(dets.scores >= score_threshold), pose) for dets, pose in others]
    return merge_detections(base, sources, merge, nms_iou)
