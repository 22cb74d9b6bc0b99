"""Speed of the environment: env steps per second, cold and warm cache, and where warm time goes.

Run: ``python benchmarks/bench_env.py [--preset latent] [--frames 20] [--threads 2] [--cold-repeats 1]
[--cold-only] [--json]`` with hydra-env installed (or ``PYTHONPATH=.``).

Plays one episode of ``--frames`` frames with every collaborator routed INTERMEDIATE (the most
expensive plan), first with an empty message cache (cold: LiDAR, every agent's encode/decode and
the ego's local decodings are computed) and then ``--repeats`` times again with the same seed
(warm: those come from the cache, the stage-1 cache is cleared; only the action-dependent fusion,
late fusion and scoring run), and once more as an exact replay (stage-1 fusion cached as well).
Prints steps/s (median over warm episodes), the share of warm-step time spent outside the neural
networks (everything but the fusion net's forward: NMS/decoding, late fusion, ground truth, AP,
observation packing, bookkeeping) and the cache's size in entries and MB.
``--cold-repeats N`` plays the cold episode N times, emptying both caches in between, and reports
the median (``--cold-only`` skips the warm and replay episodes), with the LiDAR scans ray-cast per
cold episode (each distinct scan should be cast once).
Targets: >= 15 warm and >= 3 cold steps/s (a router trains on warm steps, a benchmark run is
mostly cold), outside-NN share < 30 % (the networks, not the bookkeeping, should set the pace).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra_env  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402


def play(env, seed: int) -> tuple[float, int]:  # noqa: ANN001
    """Seconds and steps of one episode with every collaborator INTERMEDIATE (reset not timed)."""
    obs, _ = env.reset(seed=seed)
    steps, t0 = 0, time.perf_counter()
    while env.agents:
        env.step({a: np.array([0, 0]) if a == "ego" else 2 for a in env.agents})
        steps += 1
    return time.perf_counter() - t0, steps


def count_casts(env) -> list[int]:  # noqa: ANN001
    """Count the ray casts of ``env``'s frame source (its ``scan`` calls) into the returned cell."""
    casts = [0]
    scan = env.source.scan

    def counted(*a, **k):  # noqa: ANN002, ANN003, ANN202
        casts[0] += 1
        return scan(*a, **k)

    env.source.scan = counted  # instance attribute: only this benchmark's source is instrumented
    return casts


def time_fusion_net(env) -> list[float]:  # noqa: ANN001
    """Accumulate the seconds inside the fusion net's forward (warp + pyramid fusion + fused head),
    the NN part of a warm step, into the returned cell."""
    model = env.messages.collaborative
    inner = model.fused_outputs
    nn_time = [0.0]

    def timed(*a, **k):  # noqa: ANN002, ANN003, ANN202
        t0 = time.perf_counter()
        out = inner(*a, **k)
        nn_time[0] += time.perf_counter() - t0
        return out

    model.fused_outputs = timed  # instance attribute: only this benchmark's model is instrumented
    return nn_time


def play_cold(env, seed: int, repeats: int, casts: list[int]) -> tuple[list[float], list[int], int]:  # noqa: ANN001
    """Steps/s and ray casts of ``repeats`` cold episodes (both caches emptied before each but the first)."""
    rates, cast_counts, steps = [], [], 0
    for i in range(repeats):
        if i:
            env.messages.cache.clear()
            env.messages.stage1_cache.clear()
        casts[0] = 0
        dt, steps = play(env, seed)
        rates.append(steps / dt)
        cast_counts.append(casts[0])
    return rates, cast_counts, steps


def play_warm(env, seed: int, repeats: int,  # noqa: ANN001
              nn_time: list[float]) -> tuple[list[float], list[float], float]:
    """Steps/s and outside-NN share of ``repeats`` warm episodes, then the steps/s of an exact replay."""
    warm, shares = [], []
    for _ in range(repeats):
        env.messages.stage1_cache.clear()  # warm = messages cached; fusion (action-dependent) recomputed
        nn_time[0] = 0.0
        dt, n = play(env, seed)
        warm.append(n / dt)
        shares.append(1.0 - nn_time[0] / dt)
    dt, n = play(env, seed)  # an exact replay: same routes and poses, stage 1 from its cache too
    return warm, shares, n / dt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="latent")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold-repeats", type=int, default=1)
    ap.add_argument("--cold-only", action="store_true", help="skip the warm and exact-replay episodes")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dataset = DatasetConfig(seed=args.seed, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))
    env = hydra_env.parallel_env(args.preset, pose_noise=0.2, dataset=dataset)
    nn_time = time_fusion_net(env)
    casts = count_casts(env)
    cold, cold_casts, steps = play_cold(env, args.seed, args.cold_repeats, casts)
    result = {
        "preset": args.preset, "frames": steps, "threads": args.threads,
        "collaborators": len(env.last.routes),
        "cold_steps_per_s": round(statistics.median(cold), 2),
        "cold_steps_per_s_runs": [round(r, 2) for r in cold],
        "cold_scan_casts": cold_casts[0],
    }
    if not args.cold_only:
        warm, shares, replay = play_warm(env, args.seed, args.repeats, nn_time)
        result.update({
            "warm_steps_per_s_median": round(statistics.median(warm), 2),
            "warm_outside_nn_share_median": round(statistics.median(shares), 3),
            "exact_replay_steps_per_s": round(replay, 2),
        })
    stats = env.messages.cache.stats
    result.update({
        "cache_entries": stats.entries, "cache_mb": round(stats.nbytes / 2**20, 1),
        "cache_mb_per_frame": round(stats.nbytes / 2**20 / steps, 2),
        "load_average": os.getloadavg()[0],
    })
    if args.json:
        print(json.dumps(result))
        return
    report(result, args)


def report(result: dict, args: argparse.Namespace) -> None:
    """Print ``result`` as the human-readable summary."""
    print(f"{args.preset}: {result['frames']} frames, all collaborators INTERMEDIATE, {args.threads} threads "
          f"(load average {result['load_average']:.2f})")
    print(f"  cold cache : {result['cold_steps_per_s']:6.2f} steps/s   (target >= 3; median of {args.cold_repeats}; "
          f"{result['cold_scan_casts']} scans ray-cast per episode)")
    if not args.cold_only:
        print(f"  warm cache : {result['warm_steps_per_s_median']:6.2f} steps/s   (target >= 15; median of "
              f"{args.repeats})")
        print(f"  warm time outside the neural networks: {100 * result['warm_outside_nn_share_median']:.1f} % "
              f"(goal < 30 %)")
        print(f"  exact replay (stage-1 fusion cached too, as when a router trains on clean frames): "
              f"{result['exact_replay_steps_per_s']:.2f} steps/s")
    print(f"  cache: {result['cache_entries']} entries, {result['cache_mb']} MB ({result['cache_mb_per_frame']} MB "
          f"per frame)")


if __name__ == "__main__":
    main()
