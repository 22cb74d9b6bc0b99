"""Episode-bootstrap intervals of the bench's APs, paired differences, and ``--worlds``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from hydra_env.bench.experiments import build_jobs
from hydra_env.bench.intervals import cell_intervals, difference_pairs, paired_differences
from hydra_env.bench.report import write_outputs
from hydra_env.bench.runner import (BENCH_DATA_SEED, EpisodeResult, Job, StepRecord, accumulate, reset_seed,
                                    run_jobs, world_seeds)
from hydra_env.cli import build_parser
from hydra_env.metrics import (DetectionAccumulator, EpisodeMatches, bootstrap_ap, bootstrap_counts,
                               percentile_interval, pool_matches, precision_recall, voc_ap, voc_ap_batch)

Frame = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _boxes(xs: list[float]) -> np.ndarray:
    out = np.zeros((len(xs), 7))
    out[:, 0] = xs
    out[:, 3:6] = (4.0, 2.0, 1.5)
    return out


def _frame(rng: np.random.Generator) -> Frame:
    """A random frame: some GTs of random classes, detections near some of them plus a few strays."""
    n_gt, n_fp = int(rng.integers(1, 5)), int(rng.integers(0, 3))
    gt_x = list(rng.uniform(0, 80, n_gt))
    hit = rng.random(n_gt) < 0.7
    det_x = [x + rng.normal(0, 0.6) for x, h in zip(gt_x, hit) if h] + list(rng.uniform(0, 80, n_fp))
    gt_l = rng.integers(0, 3, n_gt)
    det_l = np.concatenate([gt_l[hit], rng.integers(0, 3, n_fp)])
    return _boxes(det_x), rng.uniform(0.05, 1.0, len(det_x)), det_l, _boxes(gt_x), gt_l


def _episodes(n: int, frames: int = 4, seed: int = 0) -> list[list[Frame]]:
    rng = np.random.default_rng(seed)
    return [[_frame(rng) for _ in range(frames)] for _ in range(n)]


def _matches(frames: list[Frame]) -> EpisodeMatches:
    acc = DetectionAccumulator()
    for f in frames:
        acc.add_frame(*f)
    return acc.matches()


def test_pooled_point_estimate_equals_the_accumulator_exactly() -> None:
    episodes = _episodes(5)
    acc = DetectionAccumulator()
    for frames in episodes:
        for f in frames:
            acc.add_frame(*f)
    parts = [_matches(frames) for frames in episodes]
    assert pool_matches(parts).table() == acc.table()  # same code, same numbers, bit for bit
    one = bootstrap_ap(parts, np.ones((1, len(parts)), dtype=int))[0]  # the "resample" that is the data itself
    table = acc.table()
    for t, thr in enumerate(table.iou_thresholds):
        assert one[t, -1] == pytest.approx(table.get(thr), abs=1e-12)
        for c, name in enumerate(table.classes):
            ref = table.get(thr, name)
            assert np.isnan(one[t, c]) if ref is None else one[t, c] == pytest.approx(ref, abs=1e-12)


def test_a_resample_equals_the_accumulator_on_the_repeated_episodes() -> None:
    parts = [_matches(frames) for frames in _episodes(4, seed=3)]
    counts = bootstrap_counts(len(parts), 40, seed=7)
    samples = bootstrap_ap(parts, counts)
    for r in range(counts.shape[0]):
        table = pool_matches([p for e, p in enumerate(parts) for _ in range(counts[r, e])]).table()
        for t, thr in enumerate(table.iou_thresholds):
            ref = table.get(thr)
            assert np.isnan(samples[r, t, -1]) if ref is None else samples[r, t, -1] == pytest.approx(ref, abs=1e-12)


def test_voc_ap_batch_matches_voc_ap() -> None:
    rng = np.random.default_rng(1)
    tp = rng.random((6, 30)) < 0.6
    curves = [precision_recall(rng.random(30), row, 25) for row in tp]
    prec, rec = np.stack([c[0] for c in curves]), np.stack([c[1] for c in curves])
    assert voc_ap_batch(rec, prec) == pytest.approx([voc_ap(r, p) for r, p in zip(rec, prec)], abs=1e-12)


def test_interval_is_degenerate_for_identical_episodes_and_widens_when_they_differ() -> None:
    [frames] = _episodes(1, frames=6, seed=5)
    same = [_matches(frames)] * 5
    low, high = percentile_interval(bootstrap_ap(same, bootstrap_counts(5, 300, seed=0)))
    point = pool_matches(same).table().get(0.5)
    finite = ~np.isnan(low)  # low == high up to float summation order (~1e-16): repeats change no ratio
    assert finite.any() and np.allclose(low[finite], high[finite], rtol=0.0, atol=1e-12)
    assert low[1, -1] == pytest.approx(point, abs=1e-12)
    differing = [_matches(f) for f in _episodes(5, frames=6, seed=5)]
    low, high = percentile_interval(bootstrap_ap(differing, bootstrap_counts(5, 300, seed=0)))
    assert high[1, -1] - low[1, -1] > 0.01


def test_bootstrap_is_deterministic_and_the_seed_matters() -> None:
    parts = [_matches(frames) for frames in _episodes(6, seed=2)]
    a = bootstrap_ap(parts, bootstrap_counts(6, 200, seed=11))
    b = bootstrap_ap(parts, bootstrap_counts(6, 200, seed=11))
    c = bootstrap_ap(parts, bootstrap_counts(6, 200, seed=12))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))
    counts = bootstrap_counts(6, 200, seed=11)
    assert counts.shape == (200, 6) and np.all(counts.sum(axis=1) == 6)


def test_bootstrap_errors_name_the_bad_argument() -> None:
    parts = [_matches(frames) for frames in _episodes(2)]
    with pytest.raises(ValueError, match=r"counts must have shape \(R, 2\)"):
        bootstrap_ap(parts, np.ones((3, 5), dtype=int))
    with pytest.raises(ValueError, match="n_episodes"):
        bootstrap_counts(0, 10, 0)
    with pytest.raises(ValueError, match="level"):
        percentile_interval(np.zeros((3, 2)), level=1.5)


def _result(policy: str, world: int, seed: int, frames: list[Frame]) -> EpisodeResult:
    steps = [StepRecord(final=(pb.astype(np.float32), ps.astype(np.float32), pl.astype(np.int8)),
                        gt=(gb.astype(np.float32), gl.astype(np.int8)), step_ms=1.0, collaborators=0, routes={},
                        kinds={}, domain_scores={}, iterations={}, reward=0.0)
             for pb, ps, pl, gb, gl in frames]
    return EpisodeResult(Job("latent", 0.0, seed, len(frames), (), world=world), policy, steps)


def test_paired_difference_of_a_policy_with_itself_is_exactly_zero() -> None:
    episodes = _episodes(4, seed=9)
    other = _episodes(4, seed=10)
    results = [r for w, (f, g) in enumerate(zip(episodes, other))
               for r in (_result("late", BENCH_DATA_SEED + w, 0, f), _result("late_copy", BENCH_DATA_SEED + w, 0, f),
                         _result("hydra", BENCH_DATA_SEED + w, 0, g))]
    cells = cell_intervals(results, resamples=200, seed=0)
    acc = accumulate(results, lambda r: (r.job.preset, r.job.noise, r.job.tag, r.policy))
    assert {k: c.table for k, c in cells.items()} == acc  # the point estimates are today's pooled APs
    diffs = paired_differences(cells)
    same = diffs[("latent", 0.0, "", "late_copy", "late")]
    finite = ~np.isnan(same.diff)
    assert finite.any() and np.all(same.diff[finite] == 0) and np.all(same.low[finite] == 0)
    assert np.all(same.high[finite] == 0) and not same.excludes_zero(0.5)
    hydra = diffs[("latent", 0.0, "", "hydra", "late")]
    v, low, high = hydra.at(0.5)
    assert low is not None and high is not None and low <= high and v != 0.0


def test_cells_refuse_unpaired_episodes() -> None:
    f = _episodes(2)
    results = [_result("late", BENCH_DATA_SEED, 0, f[0]), _result("hydra", BENCH_DATA_SEED + 1, 0, f[1])]
    with pytest.raises(ValueError, match="same episodes"):
        cell_intervals(results, resamples=10)


def test_difference_pairs() -> None:
    pairs = difference_pairs(["no_fusion", "late", "coalign", "hydra_coalign", "hydra"])
    assert ("hydra", "late") in pairs and ("no_fusion", "late") in pairs and ("hydra", "coalign") in pairs
    assert ("hydra", "no_fusion") in pairs and ("hydra_coalign", "coalign") in pairs
    assert ("late", "late") not in pairs and ("hydra", "hydra_coalign") not in pairs
    assert len(pairs) == len(set(pairs))
    assert difference_pairs(["hydra(tau=0.1)", "hydra(tau=0.2)"]) == []


def test_world_seeds_and_their_errors() -> None:
    assert world_seeds(1) == (BENCH_DATA_SEED,) and world_seeds(3) == (4242, 4243, 4244)
    assert world_seeds(8101 - BENCH_DATA_SEED)[-1] == 8100
    with pytest.raises(ValueError, match=r"--worlds 3860 from --first-world 4242 would play dataset seed 8101.*--worlds <= 3859"):
        world_seeds(3860)
    assert world_seeds(3, first=7001) == (7001, 7002, 7003)  # the held-out acceptance worlds
    with pytest.raises(ValueError, match=r"seed 9000.*choose another --first-world"):
        world_seeds(2, first=9000)
    with pytest.raises(ValueError, match="--first-world must be an integer >= 0"):
        world_seeds(2, first=-1)
    with pytest.raises(ValueError, match="--worlds must be an integer >= 1; got 0"):
        world_seeds(0)
    with pytest.raises(ValueError, match="reserved"):
        Job("latent", 0.0, 0, 4, (), world=9000)
    jobs = build_jobs(["latent"], ["late"], [0.0, 0.4], seeds=2, frames=3, worlds=3)
    assert len(jobs) == 2 * 3 * 2
    assert sorted({(j.world, j.seed) for j in jobs}) == [(w, s) for w in (4242, 4243, 4244) for s in (0, 1)]
    first, other = Job("latent", 0.0, 2, 4, ()), Job("latent", 0.0, 2, 4, (), world=4243)
    assert reset_seed(first) == 2 and reset_seed(other) != 2  # world 4242 replays the bench's old episodes


def test_fusion_experiment_plays_one_to_three_homogeneous_collaborators() -> None:
    jobs = build_jobs(["homogeneous"], ["late", "intermediate"], [0.0], seeds=1, frames=3, worlds=2, first_world=7001)
    assert [(j.world, j.tag) for j in jobs] == [(w, f"k={k}") for w in (7001, 7002) for k in (1, 2, 3)]
    for j in jobs:
        churn = dict(j.overrides)["churn"]
        assert [s.model for s in churn.initial] == ["pp-d0-s0"] * int(j.tag[2:]) and not churn.leave_out_of_range


def test_worlds_flag_parsing(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    assert parser.parse_args(["bench", "--worlds", "3"]).worlds == 3
    assert parser.parse_args(["bench"]).worlds is None  # the experiment's default
    for bad, message in (("0", "--worlds must be an integer >= 1"), ("4000", "dataset seed 8101"),
                         ("two", "expected an integer")):
        with pytest.raises(SystemExit):
            parser.parse_args(["bench", "--worlds", bad])
        err = capsys.readouterr().err
        assert "--worlds" in err and message in err, err


def test_two_world_bench_run_reports_worlds_and_intervals(tmp_path: Path) -> None:
    jobs = build_jobs(["latent"], ["late", "hydra(alignment=0)"], [0.0], seeds=1, frames=3, worlds=2)
    results = run_jobs(jobs, workers=1)
    summary = write_outputs(results, tmp_path, "test", resamples=200)
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["worlds"] == [4242, 4243] and sorted(j["world"] for j in payload["jobs"]) == [4242, 4243]
    assert payload["bootstrap"]["resamples"] == 200 and payload["bootstrap"]["unit"] == "episode"
    totals = [r for r in payload["ap"] if r["class"] == "total"]
    assert totals and all(r["ap_low"] is not None and r["ap_low"] <= r["ap_high"] for r in totals)
    diff = [d for d in payload["differences"] if d["policy"] == "hydra(alignment=0)" and d["reference"] == "late"]
    assert len(diff) == 3 * 4 and all("excludes_zero" in d for d in diff)
    rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert {"ap_low", "ap_high"} <= set(rows[0])
    assert (tmp_path / "differences.csv").stat().st_size > 0
    report = (tmp_path / "report.md").read_text()
    assert "2 world(s) (dataset seeds 4242..4243)" in report and "paired differences" in report
    assert summary["tables"] == accumulate(results, lambda r: (r.job.preset, r.job.noise, r.job.tag, r.policy))
