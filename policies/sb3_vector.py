"""`SB3VectorEnv`: a Gymnasium 1.x vector env (e.g. ``CentralRouterVectorEnv``) as a Stable-Baselines3 ``VecEnv``.

SB3 keeps its own vector API: ``step_async`` / ``step_wait`` returning ``(obs, rewards, dones, infos)``
with one info dict per env, the last observation of an ended episode in
``infos[i]["terminal_observation"]``, ``"TimeLimit.truncated"`` for truncations, and the new
episode's first observation already in ``obs``. That is Gymnasium's ``SAME_STEP`` autoreset, so the
adapter asks for it and only reshapes what the vector env returns: the transitions are the ones
SB3's own ``DummyVecEnv`` / ``SubprocVecEnv`` would produce over the same envs and seeds
(``seed(s)`` seeds env ``i`` with ``s + i`` at the next reset, as SB3 does; tested).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvObs, VecEnvStepReturn

__all__ = ["SB3VectorEnv"]


class SB3VectorEnv(VecEnv):
    """Wrap a Gymnasium ``VectorEnv`` whose ``metadata["autoreset_mode"]`` is ``SAME_STEP``."""

    def __init__(self, vec: Any) -> None:
        mode = vec.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3VectorEnv needs a vector env with autoreset_mode SAME_STEP (SB3's convention); "
                             f"got {mode!r}")
        self.vec = vec
        super().__init__(vec.num_envs, vec.single_observation_space, vec.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self) -> VecEnvObs:
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options[0] if self._options and self._options[0] else None
        obs, infos = self.vec.reset(seed=seeds, options=options)
        self.reset_infos = [self._env_info(infos, i) for i in range(self.num_envs)]
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        obs, rewards, terminated, truncated, infos = self.vec.step(self._actions)
        self._actions = None
        dones = np.logical_or(terminated, truncated)
        out = []
        for i in range(self.num_envs):
            if dones[i]:  # the step's own info is under final_info; the top level holds the new episode's
                info = self._env_info(infos["final_info"], i)
                info["terminal_observation"] = infos["final_obs"][i]
                self.reset_infos[i] = self._env_info(infos, i)
            else:
                info = self._env_info(infos, i)
            info["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
            out.append(info)
        return obs, np.asarray(rewards, dtype=np.float32), dones, out

    @staticmethod
    def _env_info(infos: dict[str, Any], i: int) -> dict[str, Any]:
        """Env ``i``'s own info dict out of Gymnasium's batched infos (keys its ``_key`` mask sets)."""
        out = {}
        for key, value in infos.items():
            if key.startswith("_") or key in ("final_obs", "final_info"):
                continue
            mask = infos.get(f"_{key}")
            if mask is not None and not mask[i]:
                continue
            out[key] = SB3VectorEnv._env_info(value, i) if isinstance(value, dict) else value[i]
        return out

    def close(self) -> None:
        self.vec.close()

    def get_attr(self, attr_name: str, indices: Any = None) -> list[Any]:
        values = self.vec.get_attr(attr_name)
        return [values[i] for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: Any = None) -> None:
        raise AttributeError(f"SB3VectorEnv: setting {attr_name!r} on the envs is not supported (their state is "
                             f"the vector env's)")

    def env_method(self, method_name: str, *method_args: Any, indices: Any = None, **method_kwargs: Any) -> list[Any]:
        values = self.vec.call(method_name, *method_args, **method_kwargs)
        return [values[i] for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: Any = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _get_indices(self, indices: Any) -> Sequence[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return list(indices)
