"""Speed of the message store: env steps/s of HyDRA's plan with a warm store vs the cold env.

Run: ``python benchmarks/bench_message_store.py [--preset latent] [--frames 10] [--repeats 3]
[--threads 1] [--noise 0.4] [--store DIR] [--json]`` with hydra-env installed (or ``PYTHONPATH=.``).

Builds a store of one sequence of ``--frames`` frames for the preset (``build_message_store``, timed;
into a temp folder unless ``--store`` names one to build or reuse), then plays ``--repeats`` episodes
of HyDRA (``policies/hydra.py``, AG-PGO) twice over:

* **cold**: a fresh env per episode, so LiDAR, every agent's encode / decode and the ego's local
  decodings are computed (what an episode costs without a store);
* **warm store**: one env with ``EnvConfig.message_store``, both of its caches emptied before each
  episode, so the products come from the store alone (the page cache holds its files, warm after
  the build); stage-1 fusion, AG-PGO, late fusion and scoring still run.

Times ``env.step`` alone (the policy's ``act`` is reported apart), and checks that both runs gave
the same rewards. The acceptance of issue 30 wants warm store >= 5x cold for ``latent``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hydra_env.config import make_config  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.env.parallel_env import HydraParallelEnv  # noqa: E402
from hydra_env.env.store_build import build_message_store  # noqa: E402
from policies.hydra import HyDRA  # noqa: E402


def play(env: HydraParallelEnv, seed: int) -> tuple[float, float, int, list[float]]:
    """Seconds in ``step``, seconds in HyDRA's ``act``, steps and the ego's rewards of one episode."""
    policy = HyDRA()
    obs, infos = env.reset(seed=seed)
    policy.reset(env)
    step_s = act_s = 0.0
    rewards: list[float] = []
    while env.agents:
        t0 = time.perf_counter()
        actions = policy.act(obs, infos)
        t1 = time.perf_counter()
        obs, r, _, _, infos = env.step(actions)
        step_s += time.perf_counter() - t1
        act_s += t1 - t0
        rewards.append(float(r["ego"]))
    return step_s, act_s, len(rewards), rewards


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="latent")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--noise", type=float, default=0.4, help="pose noise sigma (m and deg)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--store", type=Path, default=None, help="store folder (default: a temp folder)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dataset = DatasetConfig(seed=args.seed, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))
    config = make_config(args.preset, args.noise, dataset=dataset)
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store or Path(tmp) / "store"
        t0 = time.perf_counter()
        if not (store / "manifest.json").is_file():
            build_message_store(store, config, progress=False)
        build_s = time.perf_counter() - t0
        cold, cold_rewards, act = [], None, []
        for _ in range(args.repeats):
            step_s, act_s, n, cold_rewards = play(HydraParallelEnv(config), args.seed)
            cold.append(n / step_s)
            act.append(act_s / n)
        env = HydraParallelEnv(make_config(args.preset, args.noise, dataset=dataset, message_store=str(store)))
        warm, warm_rewards = [], None
        for _ in range(args.repeats):
            env.messages.cache.clear()
            env.messages.stage1_cache.clear()
            step_s, _, n, warm_rewards = play(env, args.seed)
            warm.append(n / step_s)
        stats = env.messages.store.stats  # type: ignore[union-attr]
        size = env.messages.store.nbytes  # type: ignore[union-attr]
    result = {"preset": args.preset, "frames": args.frames, "steps": n, "threads": args.threads, "noise": args.noise,
              "build_s": round(build_s, 1), "store_mb": round(size / 2**20, 1),
              "cold_steps_per_s": round(statistics.median(cold), 2), "cold_runs": [round(r, 2) for r in cold],
              "store_steps_per_s": round(statistics.median(warm), 2), "store_runs": [round(r, 2) for r in warm],
              "speedup": round(statistics.median(warm) / statistics.median(cold), 2),
              "hydra_act_ms": round(1e3 * statistics.median(act), 2),
              "same_rewards": cold_rewards == warm_rewards, "store_hits": stats.hits, "store_misses": stats.misses,
              "load_average": os.getloadavg()[0]}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.preset}, HyDRA's plan, sigma {args.noise}: {n} steps, {args.threads} thread(s) "
          f"(load average {result['load_average']:.2f})")
    print(f"  store: built in {result['build_s']} s, {result['store_mb']} MB")
    print(f"  cold env    : {result['cold_steps_per_s']:6.2f} steps/s  {result['cold_runs']}")
    print(f"  warm store  : {result['store_steps_per_s']:6.2f} steps/s  {result['store_runs']}  "
          f"({result['speedup']}x; target >= 5x)")
    print(f"  HyDRA's act : {result['hydra_act_ms']} ms a step (not in the figures above)")
    print(f"  same rewards: {result['same_rewards']}; store reads {stats.hits}, misses {stats.misses}")


if __name__ == "__main__":
    main()
