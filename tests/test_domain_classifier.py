"""HyDRA's Soft-AP domain score against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from policies.domain_classifier import soft_ap


def boxes(*xs: float) -> np.ndarray:
    return np.array([[x, 0.0, 0.8, 4.0, 2.0, 1.5, 0.0] for x in xs]).reshape(-1, 7)


def test_perfect_decoding_scores_one() -> None:
    b = boxes(0, 10, 20)
    r = soft_ap(b, np.array([0.9, 0.8, 0.7]), b, np.array([0.9, 0.8, 0.7]))
    assert r.score == pytest.approx(1.0) and r.matches == 3


def test_empty_predictions_or_pseudo_gt_score_zero() -> None:
    assert soft_ap(boxes(), np.zeros(0), boxes(0), np.array([0.9])).score == 0.0
    assert soft_ap(boxes(0), np.array([0.9]), boxes(), np.zeros(0)).score == 0.0


def test_confidence_gap_lowers_the_score_by_the_formula() -> None:
    b = boxes(0)
    r = soft_ap(b, np.array([0.5]), b, np.array([0.9]), sigma=0.2)
    # one pair, IoU 1: q = sqrt(exp(-0.4 / 0.2) * 1) = exp(-1); P_1 = q, R_1 = q / 1
    assert r.score == pytest.approx(np.exp(-1.0) ** 2)


def test_shift_iou_and_unmatched_predictions_by_hand() -> None:
    gt = boxes(0, 10)
    # pred 0 shifted 1 m along x (IoU = 3/5), pred 1 far from everything (unmatched, q = 0), lower score
    pred = boxes(1, 50)
    r = soft_ap(pred, np.array([0.9, 0.3]), gt, np.array([0.9, 0.8]), sigma=0.1)
    q0 = np.sqrt(0.6)
    np.testing.assert_allclose(r.quality, [q0, 0.0])
    # P = [q0, q0/2], R = [q0/2, q0/2]: area = q0 * q0/2 + (q0/2) * 0
    assert r.score == pytest.approx(q0 * q0 / 2)


def test_hungarian_matching_is_one_to_one() -> None:
    gt = boxes(0)
    pred = boxes(0, 0.5)  # both overlap the single GT; only the better one matches
    r = soft_ap(pred, np.array([0.6, 0.9]), gt, np.array([0.9]), sigma=0.1)
    # order by confidence: pred 1 (x=0.5, IoU 3.5/4.5, unmatched) first, then pred 0 (IoU 1, matched)
    np.testing.assert_allclose(r.quality, [0.0, np.exp(-3.0 / 2)])
    assert r.matches == 1


def test_sigma_must_be_positive() -> None:
    with pytest.raises(ValueError, match="sigma"):
        soft_ap(boxes(0), np.array([0.9]), boxes(0), np.array([0.9]), sigma=0.0)
