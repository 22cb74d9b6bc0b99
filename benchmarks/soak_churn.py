"""Churn soak: resident memory, cache accounting and id freshness over many steps of the ``churn`` preset.

Run: ``python benchmarks/soak_churn.py --steps 10000 --cache-mb 1024 --out soak.csv [--plot soak.png]``
with hydra-env installed (or from the repo root).

Plays episodes back to back with random actions (every route, alignment and smoothing choice) and
every ``--every`` steps records the process's RSS, what the message cache accounts for, glibc's
heap in use / free, and steps/s. Each step checks that no agent id comes back within its episode
(ids are fresh per episode). At the end it prints a JSON summary: RSS at steps 100 / 1000 / 2500 /
5000 / 7500 / 10000 (those reached), its maximum, the least-squares slope of RSS over the last half
(MB per 1000 steps), steps/s, and whether RSS stayed within ``cache_mb + --margin-mb`` (issue 13:
600 MB) and flat over the last half (slope below ``--max-slope``). Exit status 1 if either check or
the id check fails.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import hydra_env  # noqa: E402
from hydra_env.runtime import heap_stats  # noqa: E402

REPORT_STEPS = (100, 1000, 2500, 5000, 7500, 10000)
FIELDS = ("step", "rss_mb", "cache_mb_accounted", "cache_entries", "heap_in_use_mb", "heap_free_mb", "heap_top_mb",
          "heap_trims", "steps_per_s", "episodes", "elapsed_s")


def rss_mb() -> float:
    """Resident set size of this process in MB (``VmRSS`` of ``/proc/self/status``)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


@dataclass
class IdChecker:
    """Checks that every agent id is fresh within its episode: once it has left, it never comes back."""

    live: set[str] = field(default_factory=set)
    gone: set[str] = field(default_factory=set)
    violations: list[str] = field(default_factory=list)

    def reset(self, agents: list[str]) -> None:
        self.live, self.gone = set(agents), set()

    def step(self, agents: list[str], terminations: dict[str, bool], step: int) -> None:
        """Agents after a step; ``terminations`` marks those that left during it."""
        now = set(agents)
        back = now & self.gone
        if back:
            self.violations.append(f"step {step}: ids {sorted(back)} reused within the episode")
        self.gone |= {a for a, t in terminations.items() if t} | (self.live - now)
        self.live = now


def random_actions(env, rng: np.random.Generator) -> dict:  # noqa: ANN001
    """A uniformly random action for every live agent (ego: alignment, smoothing; others: route)."""
    return {a: np.array([rng.integers(3), rng.integers(2)]) if a == "ego" else int(rng.integers(3))
            for a in env.agents}


def soak(steps: int, cache_mb: float, every: int = 50, seed: int = 0, pose_noise: float = 0.2,
         on_sample: Callable[[dict], None] | None = None) -> tuple[list[dict], IdChecker]:
    """Play ``steps`` churn steps; a sample row (``FIELDS``) every ``every`` steps (and at the end)."""
    env = hydra_env.parallel_env("churn", pose_noise=pose_noise, seed=seed, cache_mb=cache_mb)
    rng = np.random.default_rng(seed)
    ids = IdChecker()
    env.reset(seed=seed)
    ids.reset(env.agents)
    episodes, rows = 1, []
    t0 = t_last = time.perf_counter()
    last_step = 0
    for i in range(1, steps + 1):
        _, _, terminations, _, _ = env.step(random_actions(env, rng))
        if env.agents:
            ids.step(env.agents, terminations, i)
        else:
            env.reset()
            ids.reset(env.agents)
            episodes += 1
        if i % every == 0 or i == steps:
            now = time.perf_counter()
            row = sample(env, i, episodes, (i - last_step) / (now - t_last), now - t0)
            t_last, last_step = now, i
            rows.append(row)
            if on_sample is not None:
                on_sample(row)
    env.close()
    return rows, ids


def sample(env, step: int, episodes: int, steps_per_s: float, elapsed: float) -> dict:  # noqa: ANN001
    """One row of the curve (``FIELDS``)."""
    heap = heap_stats() or {"in_use": 0, "free": 0, "top": 0}
    stats = env.messages.cache.stats
    return {"step": step, "rss_mb": round(rss_mb(), 1), "cache_mb_accounted": round(stats.nbytes / 2**20, 1),
            "cache_entries": stats.entries, "heap_in_use_mb": round(heap["in_use"] / 2**20, 1),
            "heap_free_mb": round(heap["free"] / 2**20, 1), "heap_top_mb": round(heap["top"] / 2**20, 1),
            "heap_trims": env.messages.heap_trimmer.trims, "steps_per_s": round(steps_per_s, 3),
            "episodes": episodes, "elapsed_s": round(elapsed, 1)}


def cpu_seconds() -> float:
    """User + system CPU time of this process (page faults included; steadier than wall time on a busy host)."""
    t = os.times()
    return t.user + t.system


def slope_mb_per_1000(rows: list[dict]) -> float:
    """Least-squares slope of RSS (MB per 1000 steps) over the last half of the run."""
    last = max(r["step"] for r in rows)
    half = [r for r in rows if r["step"] >= last / 2]
    if len(half) < 2:
        return 0.0
    x = np.array([r["step"] for r in half], dtype=np.float64)
    y = np.array([r["rss_mb"] for r in half], dtype=np.float64)
    return float(np.polyfit(x, y, 1)[0] * 1000.0)


def summarise(rows: list[dict], ids: IdChecker, cache_mb: float, margin_mb: float, max_slope: float) -> dict:
    """The figures the issue asks for, and whether the checks pass."""
    at = {}
    for s in REPORT_STEPS:
        near = [r for r in rows if r["step"] >= s]
        if near and s <= rows[-1]["step"]:
            at[s] = near[0]["rss_mb"]
    total_s = rows[-1]["elapsed_s"]
    bound = cache_mb + margin_mb
    slope = slope_mb_per_1000(rows)
    rss_max = max(r["rss_mb"] for r in rows)
    return {"steps": rows[-1]["step"], "cache_mb": cache_mb, "rss_at": at, "rss_max_mb": rss_max,
            "bound_mb": bound, "within_bound": rss_max <= bound,
            "slope_last_half_mb_per_1000_steps": round(slope, 2), "flat": abs(slope) <= max_slope,
            "cache_accounted_max_mb": max(r["cache_mb_accounted"] for r in rows),
            "heap_free_max_mb": max(r["heap_free_mb"] for r in rows), "heap_trims": rows[-1]["heap_trims"],
            "steps_per_s": round(rows[-1]["step"] / total_s, 3), "cpu_s": round(cpu_seconds(), 1),
            "episodes": rows[-1]["episodes"],
            "id_violations": ids.violations[:10], "ids_fresh": not ids.violations}


def plot(rows: list[dict], path: str, cache_mb: float, margin_mb: float) -> None:
    """RSS and the cache's accounted bytes against steps, with the bound (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(steps, [r["rss_mb"] for r in rows], label="RSS")
    ax.plot(steps, [r["cache_mb_accounted"] for r in rows], label="cache (accounted)")
    heap = [r["heap_in_use_mb"] + r["heap_free_mb"] for r in rows]
    ax.plot(steps, heap, label="malloc heap: in use + free (trimmed pages too)")
    ax.axhline(cache_mb + margin_mb, color="k", ls="--", lw=0.8, label=f"bound cache_mb + {margin_mb:g}")
    ax.set_xlabel("step")
    ax.set_ylabel("MB")
    ax.set_ylim(bottom=0)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"churn soak, cache_mb={cache_mb:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--cache-mb", type=float, default=1024.0)
    ap.add_argument("--every", type=int, default=50, help="sample interval in steps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--margin-mb", type=float, default=600.0, help="allowed RSS above cache_mb")
    ap.add_argument("--max-slope", type=float, default=10.0, help="MB per 1000 steps over the last half")
    ap.add_argument("--out", default=None, help="CSV of the curve (written as it grows)")
    ap.add_argument("--json", default=None, help="summary JSON file")
    ap.add_argument("--plot", default=None, help="PNG of the curve")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    writer, fh = None, None
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        fh = open(args.out, "w", newline="")  # noqa: SIM115 (kept open for the whole run)
        writer = csv.DictWriter(fh, fieldnames=FIELDS)
        writer.writeheader()

    def on_sample(row: dict) -> None:
        print(" ".join(f"{k}={row[k]}" for k in FIELDS), flush=True)
        if writer is not None:
            writer.writerow(row)
            fh.flush()

    rows, ids = soak(args.steps, args.cache_mb, args.every, args.seed, on_sample=on_sample)
    if fh is not None:
        fh.close()
    summary = summarise(rows, ids, args.cache_mb, args.margin_mb, args.max_slope)
    print(json.dumps(summary, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    if args.plot:
        plot(rows, args.plot, args.cache_mb, args.margin_mb)
    return 0 if summary["within_bound"] and summary["flat"] and summary["ids_fresh"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
