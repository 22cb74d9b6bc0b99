"""A random fusion policy on the PettingZoo env: the plain parallel-API loop, masks respected.

    python examples/random_rollout.py --preset churn --frames 10 --pose-noise 0.4

Each live agent samples its action from its space under its observation's ``action_mask``
(collaborators: a route; the ego: alignment and smoothing); agents join and leave as the churn
preset decides. Prints the per-step AP reward and the routes taken.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import hydra_env
from hydra_env import EGO
from hydra_env.data import DatasetConfig


def main(argv: Sequence[str] | None = None) -> float:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="churn", choices=["latent", "arch", "churn"])
    p.add_argument("--frames", type=int, default=20, help="frames of the episode")
    p.add_argument("--pose-noise", type=float, default=0.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    env = hydra_env.parallel_env(args.preset, pose_noise=args.pose_noise,
                                 dataset=DatasetConfig(seed=args.seed, num_sequences=1, num_frames=args.frames,
                                                       domains=("d0", "d1", "d2")))
    obs, infos = env.reset(seed=args.seed)
    for a in env.possible_agents:
        env.action_space(a).seed(args.seed)
    total, steps = 0.0, 0
    while env.agents:
        actions = {a: env.action_space(a).sample(mask=obs[a]["action_mask"]) for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
        total += rewards[EGO]
        steps += 1
        print(f"step {steps:3d}  AP@0.5 {rewards[EGO]:.3f}  routes {infos[EGO]['routes']}  "
              f"alignment {infos[EGO]['alignment']}")
    env.close()
    mean = total / max(steps, 1)
    print(f"mean per-step reward of the random policy: {mean:.3f}")
    return mean


if __name__ == "__main__":
    main()
