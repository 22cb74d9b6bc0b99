"""Train RLlib PPO on the churning env: ``FixedSlots`` gives the constant agent set RLlib's
``ParallelPettingZooEnv`` needs, RLlib's ``FlattenObservations`` connector turns the Dict
observations into the flat vectors its default models take.

    pip install -e '.[rllib]'
    python examples/rllib_router.py --iterations 5 --frames 8

Two policies: ``ego`` (``MultiDiscrete([3, 2])``: alignment, smoothing) and ``slot``, shared by
``slot_0 .. slot_3`` (``Discrete(3)``: DROP, LATE, INTERMEDIATE). RLlib's default PPO model does
not read action masks, so ``DropEmptySlots`` routes an empty slot DROP, the only action its mask
``[1, 0, 0]`` allows (``FixedSlots`` refuses any other). The reward is the team's (the frame's
AP), given to every agent; the printed return is the ego's, summed over the episode's frames.
``numeric_infos=True`` keeps the infos to a few numbers. RLlib's new API stack (the default in
ray 2.60) runs here in one process: a local env runner and a local learner, on the CPU.

With a message store of the same world (built once: ``hydra-env cache build --preset churn --seed 0
--sequences 1 --frames 8 --out /tmp/store``), ``--message-store /tmp/store`` reads every agent's
message from it instead of computing it each episode (the same episodes, faster).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping, Sequence
from typing import Any

import ray
from pettingzoo.utils.wrappers import BaseParallelWrapper
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.connectors.env_to_module import FlattenObservations
from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.rllib.utils.pre_checks.env import check_multiagent_environments
from ray.tune.registry import register_env

import hydra_env
from hydra_env.data import DatasetConfig
from hydra_env.env.wrappers import FixedSlots, slot_name

SLOTS = 4


class DropEmptySlots(BaseParallelWrapper):
    """Route every empty slot DROP (what its action mask allows), whatever the policy sampled."""

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        occupants = self.env.state_slots.occupants
        empty = {slot_name(i) for i, occupant in enumerate(occupants) if occupant is None}
        return self.env.step({a: 0 if a in empty else act for a, act in actions.items()})


def make_env(config: Mapping[str, Any]) -> ParallelPettingZooEnv:
    """The multi-agent env RLlib trains on (``config``: ``frames``, ``seed``, optionally ``message_store``)."""
    world = DatasetConfig(seed=config["seed"], num_sequences=1, num_frames=config["frames"],
                          domains=("d0", "d1", "d2"))
    store = {"message_store": config["message_store"]} if config.get("message_store") else {}
    base = hydra_env.parallel_env("churn", pose_noise=0.2, seed=config["seed"], dataset=world, **store)
    return ParallelPettingZooEnv(DropEmptySlots(FixedSlots(base, SLOTS, numeric_infos=True)))


def main(argv: Sequence[str] | None = None) -> list[float]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=5, help="PPO training iterations")
    p.add_argument("--frames", type=int, default=8, help="frames per episode of the tiny world")
    p.add_argument("--batch", type=int, default=64, help="env steps sampled per iteration")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--message-store", default="", help="a message store of the same world (hydra-env cache build)")
    args = p.parse_args(argv)
    env_config = {"frames": args.frames, "seed": args.seed, "message_store": args.message_store}

    check_multiagent_environments(make_env(env_config))  # raises ValueError on a malformed env
    print("RLlib's check_multiagent_environments passed")

    register_env("hydra_churn_fixed4", make_env)
    config = (
        PPOConfig()
        .environment("hydra_churn_fixed4", env_config=env_config)
        .env_runners(num_env_runners=0, rollout_fragment_length=args.batch,
                     env_to_module_connector=lambda env, spaces, device: FlattenObservations(multi_agent=True))
        .multi_agent(policies={"ego", "slot"},
                     policy_mapping_fn=lambda agent_id, episode, **kw: "ego" if agent_id == "ego" else "slot")
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[64, 64]))
        .training(train_batch_size_per_learner=args.batch, minibatch_size=args.batch // 2, num_epochs=2, lr=1e-3)
        .debugging(seed=args.seed)
    )
    ray.init(num_cpus=1, include_dashboard=False, ignore_reinit_error=True, log_to_driver=False)
    algo = config.build_algo()
    returns = []
    try:
        for i in range(args.iterations):
            result = algo.train()
            ego_return = result["env_runners"].get("agent_episode_returns_mean", {}).get("ego", math.nan)
            returns.append(float(ego_return))
            print(f"iteration {i + 1}: ego episode return {ego_return:.3f} "
                  f"({int(result['env_runners']['num_episodes_lifetime'])} episodes so far)")
    finally:
        algo.stop()
        ray.shutdown()
    return returns


if __name__ == "__main__":
    main()
