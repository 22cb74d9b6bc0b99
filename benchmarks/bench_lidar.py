"""Speed of LiDAR ray casting (hydra_env.world.lidar.cast_scan) on an urban-like 100-box scene.

Run: ``python benchmarks/bench_lidar.py [--repeats 20] [--brute-repeats 3] [--seed 0]``

Prints, per sensor domain (d0 / d1 / d2), the median wall time of a culled scan, of the
exhaustive scan (``cull=False``: every ray against every box, same kernel) and of a naive
per-box reference loop, plus a per-stage breakdown of the culled scan. Budget: d0 (32 x 1024)
at most 15 ms.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hydra_env.world import lidar  # noqa: E402
from hydra_env.world.domains import get_domain  # noqa: E402
from hydra_env.world.lidar import LidarSpec, boxes_to_sensor_frame, cast_scan  # noqa: E402

SENSOR_POSE = np.array([0.0, 0.0, 1.8, 0.05])
BUDGET_MS = {"d0": 15.0}


@dataclass
class Args:
    repeats: int = 20
    """Timed repeats of the culled scan per domain (median reported)."""
    brute_repeats: int = 3
    """Timed repeats of the exhaustive and naive references."""
    seed: int = 0
    """Seed of the scene generator."""


def urban_scene(seed: int = 0, n: int = 100) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A straight 4-lane road along x with the sensor's own car at the origin: moving and parked
    cars, trucks, pedestrians on the sidewalks, building walls and poles. Returns boxes (n, 7),
    ids (n,) and reflectivities (n,); box 0 is the sensor's own vehicle."""
    g = np.random.default_rng(seed)
    rows: list[list[float]] = [[0.0, 0.0, 0.78, 4.6, 1.9, 1.56, 0.0]]  # own vehicle
    refl: list[float] = [0.5]

    def add(x, y, l, w, h, yaw, r):
        rows.append([x, y, h / 2.0, l, w, h, yaw])
        refl.append(r)

    counts = {"car": 38, "parked": 14, "truck": 8, "ped": 20, "wall": 12, "pole": n - 1 - 92}
    lanes = [-5.25, -1.75, 1.75, 5.25]
    for _ in range(counts["car"]):
        lane = lanes[g.integers(4)]
        x = g.uniform(-80, 80)
        if abs(x) < 6 and abs(lane) < 2:
            x += 12 * np.sign(x + 1e-9)
        add(x, lane + g.normal(0, 0.2), g.uniform(4.0, 4.9), g.uniform(1.7, 2.0), g.uniform(1.4, 1.7),
            (0.0 if lane < 0 else math.pi) + g.normal(0, 0.05), g.uniform(0.3, 0.9))
    for _ in range(counts["parked"]):
        add(g.uniform(-70, 70), g.choice([-8.0, 8.0]), 4.5, 1.85, 1.5, g.normal(0, 0.1), g.uniform(0.3, 0.9))
    for _ in range(counts["truck"]):
        lane = lanes[g.integers(4)]
        x = g.uniform(15, 90) * g.choice([-1, 1])
        add(x, lane, g.uniform(8, 12), 2.5, g.uniform(3.0, 3.8), (0.0 if lane < 0 else math.pi), 0.6)
    for _ in range(counts["ped"]):
        add(g.uniform(-50, 50), g.choice([-1, 1]) * g.uniform(9.5, 12.0), 0.5, 0.6, g.uniform(1.5, 1.9),
            g.uniform(-math.pi, math.pi), g.uniform(0.2, 0.6))
    for k in range(counts["wall"]):
        side = 1 if k % 2 else -1
        add(-90 + 15 * k + g.uniform(0, 4), side * 14.0, g.uniform(12, 28), 0.5, g.uniform(6, 15),
            g.normal(0, 0.02), g.uniform(0.2, 0.5))
    for k in range(counts["pole"]):
        add(-60 + 20 * k, (-1) ** k * 9.2, 0.25, 0.25, 6.0, 0.0, 0.8)
    boxes = np.asarray(rows)
    return boxes, np.arange(len(boxes), dtype=np.int64), np.asarray(refl)


def naive_reference(spec: LidarSpec, pose: np.ndarray, boxes: np.ndarray, exclude: int) -> np.ndarray:
    """Per box, all rays at once (as a first prototype would): nearest box distance per ray."""
    elev, az = spec.elevations(), spec.azimuths()
    e, a = np.meshgrid(elev, az, indexing="ij")
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    sb = boxes_to_sensor_frame(boxes, pose)
    for k, b in enumerate(sb):
        if k == exclude:
            continue
        c, s = math.cos(b[6]), math.sin(b[6])
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        o = rot.T @ (-b[:3])
        dl = d @ rot
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-b[3:6] / 2 - o) / dl, (b[3:6] / 2 - o) / dl
        tn, tf = np.minimum(t1, t2).max(1), np.maximum(t1, t2).min(1)
        ok = (tn <= tf) & (tn > 1e-6)
        best[ok] = np.minimum(best[ok], tn[ok])
    return best


def median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (caches, allocator)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def stage_breakdown(spec: LidarSpec, boxes: np.ndarray, repeats: int) -> dict[str, float]:
    """Median ms of the culled scan's stages (internal functions of hydra_env.world.lidar)."""
    sb = boxes_to_sensor_frame(boxes[1:], SENSOR_POSE)
    windows = median_ms(lambda: lidar._box_windows(spec, sb, 0.0, True), repeats)
    hits = median_ms(lambda: lidar._box_hits(spec, sb, 0.0, True), repeats)
    i_lo, i_n, j_lo, j_n = lidar._box_windows(spec, sb, 0.0, True)
    pairs = int((i_n * j_n).sum())
    n_hits = lidar._box_hits(spec, sb, 0.0, True).t.size
    return {"windows": windows, "pairs+slab": hits - windows, "pairs": pairs, "hits": n_hits}


def main(args: Args) -> int:
    boxes, ids, refl = urban_scene(args.seed)
    print(f"scene: {len(boxes)} boxes (incl. the sensor's own car, excluded), sensor at "
          f"{SENSOR_POSE[2]} m; median of {args.repeats} (culled) / {args.brute_repeats} (references)")
    header = (f"{'domain':<7}{'rays':>8}{'points':>8}{'culled ms':>11}{'windows':>9}{'slab':>7}"
              f"{'rest':>7}{'pairs':>9}{'exhaust. ms':>13}{'naive ms':>10}{'speed-up':>10}")
    print(header)
    print("-" * len(header))
    failed = False
    for name in ("d0", "d1", "d2"):
        spec = get_domain(name)

        def culled(spec=spec):
            return cast_scan(spec, SENSOR_POSE, boxes, ids, np.random.default_rng(1), refl, [0])

        t_cull = median_ms(culled, args.repeats)
        stages = stage_breakdown(spec, boxes, args.repeats)
        t_full = median_ms(lambda: cast_scan(spec, SENSOR_POSE, boxes, ids, np.random.default_rng(1),
                                             refl, [0], cull=False), args.brute_repeats)
        t_naive = median_ms(lambda: naive_reference(spec, SENSOR_POSE, boxes, 0), args.brute_repeats)
        scan = culled()
        same = cast_scan(spec, SENSOR_POSE, boxes, ids, np.random.default_rng(1), refl, [0], cull=False)
        assert np.array_equal(scan.points, same.points) and np.array_equal(scan.hit_ids, same.hit_ids)
        rest = t_cull - stages["windows"] - stages["pairs+slab"]
        print(f"{name:<7}{spec.num_rays:>8}{scan.num_points:>8}{t_cull:>11.2f}{stages['windows']:>9.2f}"
              f"{stages['pairs+slab']:>7.2f}{rest:>7.2f}{stages['pairs']:>9}{t_full:>13.1f}{t_naive:>10.1f}"
              f"{t_naive / t_cull:>9.0f}x")
        if name in BUDGET_MS and t_cull > BUDGET_MS[name]:
            print(f"  !! {name} over its {BUDGET_MS[name]} ms budget")
            failed = True
    print("columns: windows = per-box azimuth/elevation/range windows; slab = row/pair generation, "
          "slab test, hit compaction; rest = input checks, nearest-hit reduction, ground, noise, output; "
          "pairs = ray-box pairs in the windows (exhaustive: rays x 99)")
    return 1 if failed else 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=Args.repeats)
    p.add_argument("--brute-repeats", type=int, default=Args.brute_repeats)
    p.add_argument("--seed", type=int, default=Args.seed)
    ns = p.parse_args()
    sys.exit(main(Args(ns.repeats, ns.brute_repeats, ns.seed)))
