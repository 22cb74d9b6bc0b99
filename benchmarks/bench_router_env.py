"""Speed of the router's Gymnasium view: steps/s of ``CentralRouterEnv`` and its observation cost.

Run: ``python benchmarks/bench_router_env.py [--preset churn] [--frames 20] [--slots 4] [--threads 1]``

Plays one episode with random router actions on an empty cache (cold), then ``--repeats`` replays
with the same seed and actions (warm: perception and, with clean poses, stage-1 fusion come from
the caches). Reports steps/s and the share of the view's step spent building the router
observation (slot features: Hungarian matching of local decoding vs own boxes per slot) against
the underlying env step, as a ratio measured in the same run. What PPO training costs per step.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.env.central import CentralRouterEnv  # noqa: E402


class _TimedView:
    """The env's RouterObservation with its ``build`` timed."""

    def __init__(self, view) -> None:  # noqa: ANN001
        self.view, self.seconds = view, 0.0

    def build(self, *args, **kwargs):  # noqa: ANN002, ANN003, ANN201
        t = time.perf_counter()
        out = self.view.build(*args, **kwargs)
        self.seconds += time.perf_counter() - t
        return out


def play(env: CentralRouterEnv, actions: list[np.ndarray], seed: int) -> tuple[float, float, float]:
    """Seconds of the whole episode, of the view's observation building, and of the env's steps."""
    original = env.view
    env.view = timed = _TimedView(original)
    try:
        t0 = time.perf_counter()
        env.reset(seed=seed)
        step_s = 0.0
        for a in actions:
            t = time.perf_counter()
            _, _, _, trunc, _ = env.step(a)
            step_s += time.perf_counter() - t
            if trunc:
                break
        return time.perf_counter() - t0, timed.seconds, step_s
    finally:
        env.view = original


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="churn")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--slots", type=int, default=4)
    p.add_argument("--pose-noise", type=float, default=0.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    env = CentralRouterEnv(preset=args.preset, slots=args.slots, pose_noise=args.pose_noise,
                           dataset=DatasetConfig(seed=7, num_sequences=1, num_frames=args.frames,
                                                 domains=("d0", "d1", "d2")))
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(args.frames)]
    cold, cold_obs, cold_steps = play(env, actions, 0)
    warm = [play(env, actions, 0) for _ in range(args.repeats)]
    w, w_obs, _ = (statistics.median(x) for x in zip(*warm))
    print(f"{args.preset}, {args.slots} slots, {args.frames} frames, sigma {args.pose_noise:g}, {args.threads} thread(s)")
    print(f"cold: {args.frames / cold:.2f} steps/s; observation building {100 * cold_obs / cold_steps:.1f} % of step time")
    print(f"warm: {args.frames / w:.2f} steps/s (median of {args.repeats}); observation building "
          f"{1e3 * w_obs / args.frames:.2f} ms/step = {100 * w_obs / w:.1f} % of the episode")


if __name__ == "__main__":
    main()
