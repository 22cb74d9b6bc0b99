"""`CentralRouterVectorEnv`: N central-router envs stepped as one Gymnasium 1.x ``VectorEnv``.

It is the ``vector_entry_point`` of ``hydra_env/CentralRouter-v0``, so

    import gymnasium, hydra_env
    vec = gymnasium.make_vec("hydra_env/CentralRouter-v0", num_envs=8, preset="churn",
                             vectorization_mode="vector_entry_point")

returns it. Observations are the single env's ``Dict`` batched along a first axis of ``num_envs``,
actions a ``(num_envs, slots + 1)`` integer array, rewards / terminations / truncations
``(num_envs,)`` arrays, and infos Gymnasium's batched dict: each key an array over the envs with a
``_key`` boolean mask of the envs that set it. ``metadata["autoreset_mode"]`` says what happens
after an episode ends (default ``NEXT_STEP``: the next ``step`` resets that env and ignores its
action; ``SAME_STEP``: the step that ends it returns the new episode's first observation and the
last one in ``infos["final_obs"]``, which is what Stable-Baselines3 expects).

``mode="sync"`` steps the envs one after another in this process; ``mode="async"`` runs each in
a subprocess of its own (spawned, ``threads`` torch threads each) to use several cores. Every env
takes the common keyword arguments of :class:`~hydra_env.env.central.CentralRouterEnv`
(``preset``, ``slots``, ``pose_noise``, ``config``, EnvConfig overrides ...), updated by its entry
of ``env_kwargs`` when given (e.g. one pose noise per env). ``reset(seed=s)`` seeds env ``i``
with ``s + i``, as Gymnasium's vector envs do.

Why no batched fusion forward in-process: on this machine's CPU, the fusion net over 16 frames
in one call runs at a third of the throughput of 16 calls of one frame (its activations, 16 x 2
maps of 64 x 120 x 120, no longer stay in cache; ``benchmarks/bench_fusion_batch.py``) and its
floats differ in the last bits from one call per frame, which would break "batched equals one by
one". The envs are therefore stepped one by one; what batching buys on a GPU is measured by the
device check script (``docs/benchmarks.md``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv

from hydra_env.core.checks import is_int

__all__ = ["VECTOR_MODES", "CentralRouterVectorEnv"]

VECTOR_MODES = ("sync", "async")
"""``sync``: the envs in this process, one after another; ``async``: one subprocess each."""

MAX_VECTOR_ENVS = 1024
"""The most envs one vector env holds (each holds its own models and caches)."""


def _build_env(kwargs: Mapping[str, Any], threads: int | None) -> Any:
    """One CentralRouterEnv (a module-level function, so a spawned subprocess can unpickle it)."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    from hydra_env.env.central import CentralRouterEnv

    return CentralRouterEnv(**dict(kwargs))


def _autoreset(value: Any) -> AutoresetMode:
    """``value`` as an ``AutoresetMode`` (the enum or its string), ``ValueError`` naming the choices."""
    try:
        return value if isinstance(value, AutoresetMode) else AutoresetMode(value)
    except ValueError:
        raise ValueError(f"CentralRouterVectorEnv: autoreset_mode must be one of "
                         f"{[m.value for m in AutoresetMode]}; got {value!r}") from None


class CentralRouterVectorEnv(VectorEnv):
    """``num_envs`` :class:`~hydra_env.env.central.CentralRouterEnv` as one vector env (module docstring)."""

    def __init__(self, num_envs: int = 1, *, mode: str = "sync", autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
                 env_kwargs: Sequence[Mapping[str, Any]] | None = None, threads: int | None = None,
                 **kwargs: Any) -> None:
        if not is_int(num_envs) or not 1 <= num_envs <= MAX_VECTOR_ENVS:
            raise ValueError(f"CentralRouterVectorEnv: num_envs must be an int in [1, {MAX_VECTOR_ENVS}]; got {num_envs!r}")
        if mode not in VECTOR_MODES:
            raise ValueError(f"CentralRouterVectorEnv: mode must be one of {list(VECTOR_MODES)}; got {mode!r}")
        if threads is not None and (not is_int(threads) or threads < 1):
            raise ValueError(f"CentralRouterVectorEnv: threads must be an int >= 1 or None; got {threads!r}")
        reset_mode = _autoreset(autoreset_mode)
        per_env = self._per_env_kwargs(int(num_envs), env_kwargs, kwargs)
        if mode == "sync":
            fns = [functools.partial(_build_env, kw, threads) for kw in per_env]
            self._vec: VectorEnv = SyncVectorEnv(fns, autoreset_mode=reset_mode)
        else:
            fns = [functools.partial(_build_env, kw, 1 if threads is None else threads) for kw in per_env]
            self._vec = AsyncVectorEnv(fns, context="spawn", autoreset_mode=reset_mode)
        self.mode = mode
        self.num_envs = int(num_envs)
        self.single_observation_space = self._vec.single_observation_space
        self.single_action_space = self._vec.single_action_space
        self.observation_space = self._vec.observation_space
        self.action_space = self._vec.action_space
        self.metadata = {**self._vec.metadata, "autoreset_mode": reset_mode}
        self.render_mode = self._vec.render_mode
        self.spec = None

    @staticmethod
    def _per_env_kwargs(n: int, env_kwargs: Sequence[Mapping[str, Any]] | None,
                        common: Mapping[str, Any]) -> list[dict[str, Any]]:
        """Each env's CentralRouterEnv arguments: ``common`` updated by its ``env_kwargs`` entry."""
        if env_kwargs is None:
            return [dict(common) for _ in range(n)]
        if isinstance(env_kwargs, (str, bytes, Mapping)) or not isinstance(env_kwargs, Sequence):
            raise ValueError(f"CentralRouterVectorEnv: env_kwargs must be a sequence of {n} dicts; got {env_kwargs!r}")
        if len(env_kwargs) != n:
            raise ValueError(f"CentralRouterVectorEnv: env_kwargs holds {len(env_kwargs)} entries for {n} envs")
        out = []
        for i, kw in enumerate(env_kwargs):
            if not isinstance(kw, Mapping) or not all(isinstance(k, str) for k in kw):
                raise ValueError(f"CentralRouterVectorEnv: env_kwargs[{i}] must be a dict of keyword arguments; got {kw!r}")
            out.append({**common, **kw})
        return out

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return self._vec.reset(seed=seed, options=options)

    def step(self, actions: Any) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        batch = np.asarray(actions)
        if batch.shape != (self.num_envs, *self.single_action_space.shape):
            raise ValueError(f"CentralRouterVectorEnv: actions must have shape "
                             f"{(self.num_envs, *self.single_action_space.shape)} (one row per env); got {batch.shape}")
        return self._vec.step(batch)

    def render(self) -> tuple[Any, ...] | None:
        return self._vec.render()

    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call method (or read attribute) ``name`` of every env (Gymnasium's ``VectorEnv.call``)."""
        return self._vec.call(name, *args, **kwargs)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """Attribute ``name`` of every env."""
        return self._vec.get_attr(name)

    def close_extras(self, **kwargs: Any) -> None:
        vec = getattr(self, "_vec", None)  # absent when __init__ refused its arguments
        if vec is not None:
            vec.close(**kwargs)

    @property
    def np_random_seed(self) -> tuple[int, ...]:
        return self._vec.np_random_seed
