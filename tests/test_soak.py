"""Churn soak (issue 13): bounded, flat RSS and fresh ids over a long run (slow), and the soak's own checks."""

from __future__ import annotations

import importlib.util
import sys

import pytest

from conftest import ROOT


def _soak_module():  # noqa: ANN202
    """``benchmarks/soak_churn.py`` as a module (benchmarks/ is not a package)."""
    if "soak_churn" not in sys.modules:
        spec = importlib.util.spec_from_file_location("soak_churn", ROOT / "benchmarks" / "soak_churn.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules["soak_churn"] = module
        spec.loader.exec_module(module)
    return sys.modules["soak_churn"]


def test_id_checker_flags_an_id_that_comes_back_within_its_episode() -> None:
    ids = _soak_module().IdChecker()
    ids.reset(["ego", "cav_000"])
    ids.step(["ego", "cav_001"], {"ego": False, "cav_000": True, "cav_001": False}, 1)
    assert not ids.violations
    ids.step(["ego", "cav_000", "cav_001"], {}, 2)  # cav_000 left at step 1: must not return
    assert ids.violations and "cav_000" in ids.violations[0]
    ids.reset(["ego", "cav_000"])  # a new episode starts the pool again
    ids.step(["ego", "cav_000"], {}, 1)
    assert len(ids.violations) == 1


def test_summary_slope_and_bound() -> None:
    soak = _soak_module()
    rows = [{"step": s, "rss_mb": 1400.0 + max(0, s - 500) / 100, "cache_mb_accounted": 1000.0,
             "heap_free_mb": 100.0, "heap_trims": 0, "elapsed_s": s / 4, "episodes": s // 50 + 1}
            for s in range(50, 1001, 50)]
    summary = soak.summarise(rows, soak.IdChecker(), 1024.0, 600.0, 5.0)
    assert summary["slope_last_half_mb_per_1000_steps"] == pytest.approx(10.0, abs=0.01)
    assert not summary["flat"] and summary["within_bound"] and summary["rss_at"] == {100: 1400.0, 1000: 1405.0}
    assert summary["steps_per_s"] == pytest.approx(4.0)


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_churn_soak_rss_bounded_and_flat_ids_fresh() -> None:
    """1,500 churn steps with cache_mb=1024: RSS <= cache_mb + 600 MB, flat over the second half
    (least-squares slope <= 20 MB per 1000 steps), the cache at its bound, no id reused in an episode."""
    soak = _soak_module()
    cache_mb = 1024.0
    rows, ids = soak.soak(1500, cache_mb, every=25, seed=0)
    summary = soak.summarise(rows, ids, cache_mb, margin_mb=600.0, max_slope=20.0)
    print(summary)
    assert summary["ids_fresh"], summary["id_violations"]
    assert summary["within_bound"], f"RSS max {summary['rss_max_mb']} MB > {summary['bound_mb']} MB"
    assert summary["flat"], f"RSS slope {summary['slope_last_half_mb_per_1000_steps']} MB per 1000 steps"
    assert summary["cache_accounted_max_mb"] <= cache_mb + 1
