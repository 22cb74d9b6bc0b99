"""CentralRouterVectorEnv: the registered vector entry point, batched exactly as one by one, autoreset."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import hydra_env  # noqa: F401  (registers the ids)
from hydra_env.data import DatasetConfig
from hydra_env.env.central import ENV_ID, CentralRouterEnv
from hydra_env.env.vector import CentralRouterVectorEnv

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=4, domains=("d0", "d1", "d2"))
ACTIONS = [np.array([[1, 1, 2], [2, 2, 0]]), np.array([[2, 1, 1], [0, 2, 2]]), np.array([[2, 2, 2], [1, 1, 0]])]


def _assert_same_tree(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k


def test_make_vec_returns_the_vector_entry_point() -> None:
    vec = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", preset="latent", slots=2,
                             dataset=TINY)
    assert isinstance(vec.unwrapped, CentralRouterVectorEnv)
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.action_space.shape == (2, 3) and vec.single_action_space.shape == (3,)
    obs, infos = vec.reset(seed=5)
    assert obs in vec.observation_space and obs["slots"].shape[0] == 2
    assert np.array_equal(infos["_frame"], [True, True])
    vec.close()


def test_batched_equals_one_by_one() -> None:
    """Env i of the vector env is a CentralRouterEnv reset with seed + i: same observations and rewards."""
    vec = CentralRouterVectorEnv(2, preset="latent", slots=2, dataset=TINY, env_kwargs=[{"pose_noise": 0.0},
                                                                                       {"pose_noise": 0.4}])
    singles = [CentralRouterEnv(preset="latent", slots=2, dataset=TINY, pose_noise=p) for p in (0.0, 0.4)]
    obs, _ = vec.reset(seed=11)
    ones = [env.reset(seed=11 + i)[0] for i, env in enumerate(singles)]
    for i in range(2):
        _assert_same_tree({k: v[i] for k, v in obs.items()}, ones[i])
    for actions in ACTIONS:
        obs, rewards, term, trunc, infos = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(actions[i])
            _assert_same_tree({k: v[i] for k, v in obs.items()}, o)
            assert rewards[i] == r and term[i] == te and trunc[i] == tr
            assert infos["frame"][i] == info["frame"] and infos["_frame"][i]
    vec.close()


def test_next_step_autoreset_starts_a_new_episode() -> None:
    vec = CentralRouterVectorEnv(1, preset="latent", slots=2, dataset=TINY)
    vec.reset(seed=0)
    steps, trunc = 0, np.array([False])
    while not trunc[0]:
        _, _, _, trunc, _ = vec.step(np.array([[1, 1, 0]]))
        steps += 1
    assert steps == TINY.num_frames
    obs, rewards, term, trunc, infos = vec.step(np.array([[2, 2, 2]]))  # ignored: this step resets
    assert rewards[0] == 0.0 and not trunc[0] and not term[0]
    assert tuple(infos["frame"][0]) == (0, 0)  # (sequence, frame) of the new episode
    vec.close()


def test_same_step_autoreset_keeps_the_final_observation() -> None:
    vec = CentralRouterVectorEnv(1, preset="latent", slots=2, dataset=TINY, autoreset_mode="SameStep")
    vec.reset(seed=0)
    for _ in range(TINY.num_frames - 1):
        vec.step(np.array([[1, 1, 0]]))
    obs, _, _, trunc, infos = vec.step(np.array([[1, 1, 0]]))
    assert trunc[0] and infos["_final_obs"][0] and infos["final_obs"][0]["slots"].shape == obs["slots"].shape[1:]
    vec.close()


@pytest.mark.parametrize("kwargs, match", [
    ({"num_envs": 0}, "num_envs"), ({"num_envs": True}, "num_envs"), ({"mode": "threads"}, "mode"),
    ({"autoreset_mode": "Later"}, "autoreset_mode"), ({"env_kwargs": [{}]}, "2 envs"),
    ({"env_kwargs": {"pose_noise": 0.1}}, "sequence"), ({"threads": 0}, "threads"),
])
def test_bad_arguments_are_refused(kwargs: dict, match: str) -> None:
    args = {"num_envs": 2, "preset": "latent", "slots": 2, "dataset": TINY, **kwargs}
    with pytest.raises(ValueError, match=match):
        CentralRouterVectorEnv(**args)


def test_actions_of_the_wrong_shape_are_refused() -> None:
    vec = CentralRouterVectorEnv(2, preset="latent", slots=2, dataset=TINY)
    vec.reset(seed=0)
    with pytest.raises(ValueError, match="one row per env"):
        vec.step(np.array([1, 1, 0]))
    vec.close()


@pytest.mark.slow  # 25 s (two spawned interpreters importing torch); Gymnasium's AsyncVectorEnv does the work, and
# tests/test_parallel_vector.py::test_async_equals_sync covers the spawned-worker path of our own code
def test_async_mode_equals_sync() -> None:
    """The subprocess variant (spawned workers) returns what the in-process one does."""
    kw = {"preset": "latent", "slots": 2, "dataset": TINY}
    sync, spawned = CentralRouterVectorEnv(2, **kw), CentralRouterVectorEnv(2, mode="async", threads=1, **kw)
    try:
        _assert_same_tree(sync.reset(seed=3)[0], spawned.reset(seed=3)[0])
        for actions in ACTIONS[:2]:
            a, b = sync.step(actions), spawned.step(actions)
            _assert_same_tree(a[0], b[0])
            assert np.array_equal(a[1], b[1])
    finally:
        sync.close()
        spawned.close()
