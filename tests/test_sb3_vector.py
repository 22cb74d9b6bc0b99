"""SB3VectorEnv: the hydra vector env under SB3 gives SB3's own DummyVecEnv transitions, and the same PPO."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from hydra_env.data import DatasetConfig
from hydra_env.env.central import CentralRouterEnv
from hydra_env.env.vector import CentralRouterVectorEnv
from policies.sb3_vector import SB3VectorEnv

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=2, domains=("d0", "d1", "d2"))
KW = {"preset": "latent", "slots": 2, "dataset": TINY}


def _pair(n: int = 2) -> tuple[SB3VectorEnv, DummyVecEnv]:
    ours = SB3VectorEnv(CentralRouterVectorEnv(n, autoreset_mode="SameStep", **KW))
    theirs = DummyVecEnv([lambda: CentralRouterEnv(**KW) for _ in range(n)])
    for v in (ours, theirs):
        v.seed(17)
    return ours, theirs


def _same_obs(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_transitions_equal_dummy_vec_env_across_episode_ends() -> None:
    ours, theirs = _pair()
    assert _same_obs(ours.reset(), theirs.reset())
    rng = np.random.default_rng(0)
    for _ in range(2 * TINY.num_frames + 1):  # two episode ends per env
        actions = rng.integers(0, 3, size=(2, 3))
        for v in (ours, theirs):
            v.step_async(actions)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = ours.step_wait(), theirs.step_wait()
        assert _same_obs(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
        for a, b, done in zip(i1, i2, d1):
            assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"] and a["frame"] == b["frame"]
            if done:
                assert _same_obs(a["terminal_observation"], b["terminal_observation"])
    ours.close()


def test_ppo_learns_the_same_policy_on_either() -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    params = []
    for vec in _pair(1):
        model = PPO("MultiInputPolicy", vec, n_steps=8, batch_size=8, n_epochs=2, seed=0, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": [16]})
        model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's default logger makes a /tmp/SB3-* folder
        model.learn(total_timesteps=16)
        params.append([p.detach().clone() for p in model.policy.parameters()])
        vec.close()
    assert all(torch.equal(a, b) for a, b in zip(*params))


def test_needs_same_step_autoreset() -> None:
    vec = CentralRouterVectorEnv(1, **KW)
    with pytest.raises(ValueError, match="SAME_STEP"):
        SB3VectorEnv(vec)
    vec.close()
