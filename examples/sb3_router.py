"""Train a router with Stable-Baselines3 PPO on ``hydra_env/CentralRouter-v0`` and compare it with
a random router on frames it was trained on.

    python examples/sb3_router.py --steps 2048

The full recipe (held-out kinds, parallel envs, checkpoint) is ``python -m policies.train_router``;
this is the minimal version: ``gymnasium.make``, ``PPO("MultiInputPolicy", ...)``, ``learn``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import gymnasium
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger

import hydra_env  # noqa: F401 - registers hydra_env/CentralRouter-v0
from hydra_env.data import DatasetConfig
from policies.train_router import evaluate_router


def main(argv: Sequence[str] | None = None) -> tuple[float, float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=2048, help="PPO env steps")
    p.add_argument("--preset", default="latent", choices=["latent", "arch", "churn"])
    p.add_argument("--frames", type=int, default=4, help="frames per episode of the tiny world")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    world = DatasetConfig(seed=5, num_sequences=1, num_frames=args.frames, domains=("d0", "d1", "d2"))

    def make() -> gymnasium.Env:
        return gymnasium.make("hydra_env/CentralRouter-v0", preset=args.preset, slots=3, dataset=world)

    env, eval_env = make(), make()
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=8, learning_rate=1e-3, gamma=0.0,
                ent_coef=0.01, seed=args.seed, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    eval_env.action_space.seed(args.seed)
    random_reward = evaluate_router(lambda _: eval_env.action_space.sample(), eval_env, 3, 100)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no SB3 log folder (its default makes one in /tmp)
    model.learn(total_timesteps=args.steps)
    ppo_reward = evaluate_router(lambda o: model.predict(o, deterministic=True)[0], eval_env, 3, 100)
    print(f"mean per-step AP@0.5: random router {random_reward:.3f}, PPO after {args.steps} steps {ppo_reward:.3f}")
    return random_reward, ppo_reward


if __name__ == "__main__":
    main()
