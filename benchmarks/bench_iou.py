"""Speed of ``hydra_env.geometry.iou.bev_iou`` against shapely, on realistic boxes.

Scenes of 200 x 200 boxes (cars ~4 x 1.8 m, pedestrians ~0.7 x 0.7 m, trucks ~8 x 2.6 m, random
headings): ``sparse`` spreads them over 100 m x 100 m, as in a real frame, so the circumscribed-
circle prefilter rejects almost every pair; ``dense`` packs them into 10 m x 10 m (about a third
of the pairs reach the polygon computation) and ``packed`` into 3 m x 3 m (nearly all of them: the
worst case). Baselines, with polygons built before timing:

- ``shapely loop``: one ``intersection(...).area / union(...).area`` per pair, as OpenCOOD's
  ``compute_iou`` evaluates;
- ``shapely 2 vectorised``: the same with shapely's array functions, for context.

Run: ``python benchmarks/bench_iou.py`` with hydra-env installed (``pip install -e .``) or with
``PYTHONPATH=.``; ``--json`` prints the results as JSON instead of a table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import shapely
from shapely.geometry import Polygon

from hydra_env.geometry.iou import bev_iou, box_corners_bev

CLASS_SIZES = np.array([[4.0, 1.8, 1.6], [0.7, 0.7, 1.7], [8.0, 2.6, 3.2]])  # car, pedestrian, truck
CLASS_SHARE = np.array([0.6, 0.25, 0.15])
SCENES = {"sparse": 100.0, "dense": 10.0, "packed": 3.0}  # side of the square the centres are drawn in, metres


def make_boxes(rng: np.random.Generator, n: int, side: float) -> np.ndarray:
    """``n`` boxes of random class (sizes jittered by 10 %) and heading in a ``side``-metre square."""
    boxes = np.empty((n, 7))
    boxes[:, :2] = rng.uniform(-side / 2, side / 2, (n, 2))
    boxes[:, 2] = 0.0
    boxes[:, 3:6] = CLASS_SIZES[rng.choice(3, n, p=CLASS_SHARE)] * rng.uniform(0.9, 1.1, (n, 3))
    boxes[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return boxes


def shapely_loop_iou(polygons_a: list[Polygon], polygons_b: list[Polygon]) -> np.ndarray:
    out = np.empty((len(polygons_a), len(polygons_b)))
    for i, pa in enumerate(polygons_a):
        for j, pb in enumerate(polygons_b):
            out[i, j] = pa.intersection(pb).area / pa.union(pb).area
    return out


def shapely_vectorised_iou(polygons_a: np.ndarray, polygons_b: np.ndarray) -> np.ndarray:
    pa, pb = polygons_a[:, None], polygons_b[None, :]
    return shapely.area(shapely.intersection(pa, pb)) / shapely.area(shapely.union(pa, pb))


def median_seconds(fn: Callable[[], np.ndarray], repeats: int) -> tuple[float, np.ndarray]:
    """Median wall time of ``repeats`` calls (after one warm-up call) and the last result."""
    result = fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def run_scene(rng: np.random.Generator, n: int, side: float, repeats: int) -> dict[str, float]:
    a, b = make_boxes(rng, n, side), make_boxes(rng, n, side)
    polygons_a = [Polygon(c) for c in box_corners_bev(a)]
    polygons_b = [Polygon(c) for c in box_corners_bev(b)]
    arrays_a, arrays_b = np.array(polygons_a, dtype=object), np.array(polygons_b, dtype=object)

    ours_s, ours = median_seconds(lambda: bev_iou(a, b), repeats)
    loop_s, loop = median_seconds(lambda: shapely_loop_iou(polygons_a, polygons_b), max(1, repeats // 5))
    vec_s, vec = median_seconds(lambda: shapely_vectorised_iou(arrays_a, arrays_b), max(1, repeats // 5))
    centre_gap = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    radii = 0.5 * np.hypot(a[:, 3], a[:, 4])[:, None] + 0.5 * np.hypot(b[:, 3], b[:, 4])[None, :]
    return {
        "pairs": n * n,
        "prefilter_pass": float((centre_gap < radii).mean()),
        "overlapping": float((loop > 0).mean()),
        "bev_iou_ms": ours_s * 1e3,
        "shapely_loop_ms": loop_s * 1e3,
        "shapely_vectorised_ms": vec_s * 1e3,
        "speedup_vs_loop": loop_s / ours_s,
        "speedup_vs_vectorised": vec_s / ours_s,
        "max_abs_diff_vs_loop": float(np.abs(ours - loop).max()),
        "max_abs_diff_vs_vectorised": float(np.abs(ours - vec).max()),
    }


def print_table(results: dict[str, dict[str, float]]) -> None:
    header = (
        f"{'scene':8} {'pairs':>6} {'prefilter':>9} {'overlap':>7} {'bev_iou':>9} {'shapely loop':>13} "
        f"{'speed-up':>8} {'shapely vec':>12} {'speed-up':>8} {'max |diff|':>10}"
    )
    print(header)
    print("-" * len(header))
    for scene, r in results.items():
        print(
            f"{scene:8} {r['pairs']:>6} {r['prefilter_pass']:>9.1%} {r['overlapping']:>7.1%} "
            f"{r['bev_iou_ms']:>7.2f}ms {r['shapely_loop_ms']:>11.1f}ms {r['speedup_vs_loop']:>7.0f}x "
            f"{r['shapely_vectorised_ms']:>10.1f}ms {r['speedup_vs_vectorised']:>7.1f}x "
            f"{max(r['max_abs_diff_vs_loop'], r['max_abs_diff_vs_vectorised']):>10.1e}"
        )
    print("prefilter: share of pairs whose circumscribed circles overlap; overlap: share with IoU > 0")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--boxes", type=int, default=200, help="boxes per side (pairs = boxes^2)")
    parser.add_argument("--repeats", type=int, default=15, help="timed calls of bev_iou (shapely: a fifth)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    results = {scene: run_scene(rng, args.boxes, side, args.repeats) for scene, side in SCENES.items()}
    for scene, r in results.items():
        worst = max(r["max_abs_diff_vs_loop"], r["max_abs_diff_vs_vectorised"])
        assert worst <= 1e-9, f"{scene}: bev_iou disagrees with shapely by {worst:.2e}"
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print_table(results)


if __name__ == "__main__":
    main()
