"""HyDRA's training-free domain classifier: Soft-AP between an agent's boxes and the ego's decoding.

The agent's own boxes ``B_A`` are pseudo ground truth; ``B_pred`` is the ego's decoding of the
agent's feature map alone (the env's ``local_detections``). Steps (paper, Sec. "Domain classifier"):

1. one-to-one Hungarian matching (``scipy.optimize.linear_sum_assignment``) with IoU as the cost;
   pairs with zero IoU are not matches;
2. per matched prediction ``q = sqrt(S_conf * S_iou)`` with ``S_conf = exp(-|c_A - c_pred| / sigma)``
   and ``S_iou`` the pair's rotated BEV IoU; unmatched predictions have ``q = 0``;
3. predictions sorted by confidence; soft precision ``P_m = sum_{j<=m} q_j / m`` and soft recall
   ``R_m = sum_{j<=m} q_j / N_gt``; ``S_domain`` = area under the soft PR curve.

The area is the rectangle sum ``sum_m P_m (R_m - R_{m-1})`` (``R_0 = 0``), i.e. the
non-interpolated AP with soft hits: a perfect decoding (every box reproduced with its confidence)
scores 1, an empty decoding or no pseudo-GT scores 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from hydra_env.geometry import bev_iou

__all__ = ["SoftAPResult", "soft_ap", "match_quality"]


@dataclass(frozen=True)
class SoftAPResult:
    """``score`` (S_domain), per-prediction quality ``q`` in confidence order, the soft PR curve."""

    score: float
    quality: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    matches: int


def match_quality(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray, gt_scores: np.ndarray,
                  sigma: float = 0.1) -> np.ndarray:
    """``q`` per prediction (input order): Hungarian match on IoU, ``sqrt(S_conf * S_iou)``, 0 if unmatched."""
    if sigma <= 0 or not np.isfinite(sigma):
        raise ValueError(f"soft_ap: sigma must be a finite number > 0; got {sigma!r}")
    q = np.zeros(len(pred_boxes))
    if len(pred_boxes) == 0 or len(gt_boxes) == 0:
        return q
    iou = bev_iou(np.asarray(pred_boxes, dtype=np.float64), np.asarray(gt_boxes, dtype=np.float64))
    rows, cols = linear_sum_assignment(iou, maximize=True)
    hit = iou[rows, cols] > 0
    rows, cols = rows[hit], cols[hit]
    s_conf = np.exp(-np.abs(np.asarray(gt_scores)[cols] - np.asarray(pred_scores)[rows]) / sigma)
    q[rows] = np.sqrt(s_conf * iou[rows, cols])
    return q


def soft_ap(pred_boxes: np.ndarray, pred_scores: np.ndarray, gt_boxes: np.ndarray, gt_scores: np.ndarray,
            sigma: float = 0.1) -> SoftAPResult:
    """S_domain of predictions ``B_pred`` against pseudo-GT ``B_A`` (boxes ``(N, 7)`` and confidences)."""
    pred_scores = np.asarray(pred_scores, dtype=np.float64).reshape(-1)
    q = match_quality(pred_boxes, pred_scores, gt_boxes, gt_scores, sigma)
    n_gt = len(gt_boxes)
    if len(q) == 0 or n_gt == 0:
        empty = np.zeros(0)
        return SoftAPResult(0.0, q, empty, empty, 0)
    order = np.argsort(-pred_scores, kind="stable")
    q_sorted = q[order]
    cum = np.cumsum(q_sorted)
    precision = cum / np.arange(1, len(q_sorted) + 1)
    recall = cum / n_gt
    score = float(np.sum(precision * np.diff(recall, prepend=0.0)))
    return SoftAPResult(score, q_sorted, precision, recall, int(np.count_nonzero(q)))
