"""tools/oracle_headroom.py: half-frame AP and the in-sample vs cross-half choice, by hand."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

SPEC = importlib.util.spec_from_file_location("oracle_headroom", Path(__file__).resolve().parents[1] / "tools"
                                              / "oracle_headroom.py")
assert SPEC is not None and SPEC.loader is not None
headroom = importlib.util.module_from_spec(SPEC)
sys.modules["oracle_headroom"] = headroom  # dataclasses look their module up there
SPEC.loader.exec_module(headroom)

CAR = [4.0, 2.0, 1.5]


def _boxes(xy: list[tuple[float, float]]) -> np.ndarray:
    return np.array([[x, y, 0.0, *CAR, 0.0] for x, y in xy]).reshape(-1, 7)


# Ground truth: one car ahead (x = 10), one behind (x = -10).
GT = _boxes([(10.0, 0.0), (-10.0, 0.0)])
GT_LABELS = np.zeros(2, dtype=np.int64)


def _plan(routes: tuple[int, ...], xy: list[tuple[float, float]], scores: list[float]) -> object:
    return headroom.PlayedPlan(routes, 2, _boxes(xy), np.array(scores), np.zeros(len(xy), dtype=np.int64), GT,
                               GT_LABELS)


def test_half_ap_scores_each_half_on_its_own_boxes() -> None:
    p = _plan((1,), [(10.0, 0.0), (-30.0, 5.0)], [0.9, 0.8])  # a hit ahead, a false positive behind
    assert headroom.half_ap(p, ahead=True) == pytest.approx(1.0)
    assert headroom.half_ap(p, ahead=False) == pytest.approx(0.0)  # behind: the car missed, one FP
    empty = headroom.PlayedPlan((1,), 2, _boxes([]), np.zeros(0), np.zeros(0, dtype=np.int64), GT[:1], GT_LABELS[:1])
    assert headroom.half_ap(empty, ahead=False) is None  # no ground truth behind


def test_the_cross_half_choice_does_not_reward_luck() -> None:
    """Plan 0 (HyDRA's) finds both cars at 0.9, with a higher-scored FP on each side (AP 0.5 per half).
    Plan 1 loses the FP ahead only, plan 2 the FP behind only: each wins its own half by luck; chosen
    on the other half, each gives that half the FP back."""
    base = [(10.0, 0.0), (-10.0, 0.0)]
    hydra = _plan((2,), [*base, (25.0, 5.0), (-25.0, 5.0)], [0.9, 0.9, 0.95, 0.95])
    lucky_ahead = _plan((1,), [*base, (-25.0, 5.0)], [0.9, 0.9, 0.95])
    lucky_behind = _plan((0,), [*base, (25.0, 5.0)], [0.9, 0.9, 0.95])
    rows = headroom.frame_rows([hydra, lucky_ahead, lucky_behind], ((2,), 2))
    # ahead: HyDRA 0.5, in-sample best lucky_ahead 1.0, chosen behind -> lucky_behind: 0.5 ahead; and mirrored
    assert rows == [pytest.approx((0.5, 1.0, 0.5)), pytest.approx((0.5, 1.0, 0.5))]


def test_a_plan_better_everywhere_carries_over() -> None:
    base = [(10.0, 0.0), (-10.0, 0.0)]
    hydra = _plan((2,), [*base, (25.0, 5.0), (-25.0, 5.0)], [0.9, 0.9, 0.95, 0.95])
    clean = _plan((1,), base, [0.9, 0.9])  # no FP on either side (a collaborator's bad boxes dropped)
    rows = headroom.frame_rows([hydra, clean], ((2,), 2))
    assert rows == [pytest.approx((0.5, 1.0, 1.0)), pytest.approx((0.5, 1.0, 1.0))]
