"""TorchRL on the churning env: ``FixedSlots`` gives the constant agent set TorchRL's
``PettingZooWrapper`` needs; a random rollout as a TensorDict.

    python examples/torchrl_fixed_slots.py --steps 8

Groups come out as ``ego`` and ``slot`` (``slot_0 .. slot_{N-1}`` stacked); empty slots carry
``action_mask = [1, 0, 0]`` and TorchRL's masked action spec samples DROP for them.
``numeric_infos`` puts the infos in the shapes TorchRL stacks (the ego's mask is a flat numpy vector already).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import torch
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

import hydra_env
from hydra_env.data import DatasetConfig
from hydra_env.env.wrappers import FixedSlots


def main(argv: Sequence[str] | None = None) -> object:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--slots", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    base = hydra_env.parallel_env("churn", pose_noise=0.2, seed=args.seed,
                                  dataset=DatasetConfig(seed=args.seed, num_sequences=1, num_frames=args.steps + 1,
                                                        domains=("d0", "d1", "d2")))
    env = PettingZooWrapper(env=FixedSlots(base, args.slots, numeric_infos=True),
                            seed=args.seed)
    rollout = env.rollout(args.steps)
    reward = rollout["next", "ego", "reward"].reshape(-1)
    active = rollout["slot", "observation", "active"].reshape(args.steps, -1)
    print(f"groups {env.group_map}; {args.steps} steps; ego reward per step {[round(r, 3) for r in reward.tolist()]}")
    print(f"active slots per step {active.sum(-1).tolist()}")
    return rollout


if __name__ == "__main__":
    main()
