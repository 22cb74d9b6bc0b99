"""Steps/s of ``CentralRouterVectorEnv``: N router envs in this process (sync) vs one subprocess each
(async), with and without a message store, on the same frames and actions (ratios in one run).

    python benchmarks/bench_vector_env.py [--envs 2] [--preset churn] [--frames 20] [--store PATH]

Each mode plays ``--episodes`` episodes of ``--frames`` frames (world seed 0, the training world of
``policies/train_router.py``) with the same random actions, after one warm-up episode (models
loaded, caches and page cache warm). ``--store``: a store of that world (``hydra-env cache build
--preset churn --sequences 1 --frames 20 --out PATH``) read by every env. Env steps per second over
all envs; the ratio async / sync is what the subprocesses buy on this machine's cores.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hydra_env.data import DatasetConfig
from hydra_env.env.vector import CentralRouterVectorEnv


def _steps_per_s(vec: CentralRouterVectorEnv, frames: int, episodes: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    actions = [np.stack([vec.single_action_space.sample() for _ in range(vec.num_envs)]) for _ in range(frames)]
    vec.single_action_space.seed(seed)
    vec.reset(seed=seed)
    for a in actions:  # warm-up episode
        vec.step(a)
    vec.reset(seed=seed)
    t, steps = time.perf_counter(), 0
    for _ in range(episodes):
        for a in actions:
            vec.step(a)
            steps += vec.num_envs
        vec.step(actions[int(rng.integers(len(actions)))])  # NEXT_STEP: this one resets every env
    return steps / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=2)
    p.add_argument("--preset", default="churn")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--pose-noise", type=float, default=0.4)
    p.add_argument("--store", default=None, help="a message store of the world (EnvConfig.message_store)")
    args = p.parse_args()
    world = DatasetConfig(seed=0, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))
    extra = {"message_store": args.store} if args.store else {}
    results = {}
    for mode in ("sync", "async"):
        vec = CentralRouterVectorEnv(args.envs, mode=mode, threads=1, preset=args.preset, slots=4,
                                     pose_noise=args.pose_noise, dataset=world, **extra)
        try:
            results[mode] = _steps_per_s(vec, args.frames, args.episodes, seed=0)
        finally:
            vec.close()
        print(f"{mode:5s}: {results[mode]:6.2f} env steps/s ({args.envs} envs, {args.preset}, sigma {args.pose_noise}, "
              f"store {'yes' if args.store else 'no'})")
    print(f"async / sync: {results['async'] / results['sync']:.2f}x")


if __name__ == "__main__":
    main()
