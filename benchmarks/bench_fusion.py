"""Speed of feature-level collaboration: warping maps to the ego frame and pyramid fusion.

Run: ``python benchmarks/bench_fusion.py [--threads 2] [--repeats 50] [--json]`` with hydra-env
installed or with ``PYTHONPATH=.``.

Times, on the PointPillars feature grid (64 channels, 0.8 m cells, 120 x 120), in eval mode under
``torch.no_grad``:

- ``warp_to_ego`` of 4 agents' maps (and ``warp_mask`` of their valid regions);
- ``PyramidFusion`` forward for the ego alone and for 1 ego + 3 collaborators (budget: 15 ms
  with 2 threads), with the per-part breakdown of the 4-agent forward.

Each line gives the median and the minimum wall time and the median process CPU time per call.
On a machine shared with other jobs the wall medians with 2 threads are inflated by preemption
(intra-op threads wait for each other); the minimum and the 1-thread CPU time are the better
estimates of the idle-machine cost. The load average is printed for that reason.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hydra_env.perception.fusion import PyramidFusion  # noqa: E402
from hydra_env.perception.grid import BEVGrid  # noqa: E402
from hydra_env.perception.warp import warp_mask, warp_to_ego  # noqa: E402
from hydra_env.runtime import tune_allocator  # noqa: E402

GRID = BEVGrid(cell=0.8)
CHANNELS = 64
POSES = np.array([[0.0, 0.0, 0.0], [18.0, -4.0, 0.3], [-25.0, 10.0, 2.5], [5.0, 30.0, -1.2]])
BUDGET_MS = {"fusion_1_plus_3": 15.0}


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 5) -> dict[str, float]:
    """Median / min wall time and median process CPU time of ``fn`` in ms, under ``no_grad``."""
    with torch.no_grad():
        for _ in range(warmup):
            fn()
        wall, cpu = [], []
        for _ in range(repeats):
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
    ms = 1e3
    return {"median_ms": statistics.median(wall) * ms, "min_ms": min(wall) * ms, "cpu_ms": statistics.median(cpu) * ms}


def fusion_parts(net: PyramidFusion, x: torch.Tensor, valid: torch.Tensor, repeats: int) -> dict[str, dict[str, float]]:
    """Timings of the pyramid backbone, confidence heads + weighted sums, and the decoder."""
    counts = [len(x)]
    with torch.no_grad():
        pyramid = net.multiscale(x)
        logits = [head(p) for head, p in zip(net.confidence, pyramid)]
        fused = [net._fuse_scale(p, lg, [valid], counts, s) for p, lg, s in zip(pyramid, logits, net.strides)]

    def fuse_all() -> None:
        for head, p, s in zip(net.confidence, pyramid, net.strides):
            net._fuse_scale(p, head(p), [valid], counts, s)

    return {
        "backbone": time_call(lambda: net.multiscale(x), repeats),
        "confidence_and_weighted_sum": time_call(fuse_all, repeats),
        "decode": time_call(lambda: net.decode(fused), repeats),
    }


def run(threads: int, repeats: int) -> dict[str, object]:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    maps = torch.randn(len(POSES), CHANNELS, GRID.ny, GRID.nx).relu()
    net = PyramidFusion(CHANNELS, GRID).eval()
    warped = warp_to_ego(maps, GRID, POSES)
    valid = warp_mask(GRID, POSES)
    results: dict[str, object] = {
        "threads": threads,
        "load_average": os.getloadavg(),
        "parameters": sum(p.numel() for p in net.parameters()),
        "warp_to_ego_4": time_call(lambda: warp_to_ego(maps, GRID, POSES), repeats),
        "warp_mask_4": time_call(lambda: warp_mask(GRID, POSES), repeats),
        "fusion_ego_only": time_call(lambda: net(warped[:1]), repeats),
        "fusion_1_plus_3": time_call(lambda: net(warped, valid), repeats),
    }
    results["fusion_1_plus_3_parts"] = fusion_parts(net, warped, valid, repeats)
    return results


def print_results(r: dict[str, object]) -> None:
    load = ", ".join(f"{v:.2f}" for v in r["load_average"])  # type: ignore[attr-defined]
    print(f"threads {r['threads']}, load average {load}, PyramidFusion parameters {r['parameters']:,}")
    print(f"{'':34} {'median':>9} {'min':>9} {'cpu':>9}")
    rows = [(k, r[k]) for k in ("warp_to_ego_4", "warp_mask_4", "fusion_ego_only", "fusion_1_plus_3")]
    rows += [(f"  {k}", v) for k, v in r["fusion_1_plus_3_parts"].items()]  # type: ignore[union-attr]
    for name, t in rows:
        budget = BUDGET_MS.get(name)
        note = f"  (budget {budget:.0f} ms)" if budget else ""
        times = " ".join(f"{t[k]:>7.2f}ms" for k in ("median_ms", "min_ms", "cpu_ms"))  # type: ignore[index]
        print(f"{name:34} {times}{note}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2], help="torch intra-op thread counts to run")
    parser.add_argument("--repeats", type=int, default=50, help="timed calls per measurement")
    parser.add_argument("--json", action="store_true", help="print results as JSON")
    args = parser.parse_args()
    tune_allocator()  # as the env does
    results = [run(t, args.repeats) for t in args.threads]
    if args.json:
        print(json.dumps(results, indent=2))
        return
    for r in results:
        print_results(r)
        print()


if __name__ == "__main__":
    main()
