"""`ParallelVectorEnv`: N PettingZoo parallel envs of hydra-env stepped as one, in dicts of batched arrays.

The batched counterpart of :class:`~hydra_env.env.parallel_env.HydraParallelEnv` (or of its
:class:`~hydra_env.env.wrappers.FixedSlots` view), in the layout AgileRL's ``AsyncPettingZooVecEnv``
uses: every dict is keyed by the *possible* agents and holds one row per env.

* ``observations[agent]``: the agent's observation batched along a first axis of ``num_envs``
  (Gymnasium's ``batch_space`` layout, nested for ``Dict`` spaces); rows of envs where the agent
  is not present are zeros.
* ``rewards[agent]``, ``terminations[agent]``, ``truncations[agent]``: ``(num_envs,)`` arrays (0 /
  False where absent).
* ``infos[agent]``: Gymnasium's batched infos, each key an array over the envs with a ``_key``
  mask of the envs that set it.
* ``active[agent]`` (a property, ``(num_envs,)`` bool): whether the agent is live in each env after
  the last ``reset`` / ``step``. Agents leave and arrive in each env on its own (churn); the row of
  an agent that left in this step still carries its last observation and its truncation, and is
  inactive from then on. SuperSuit's Markov vector wrapper assumes a constant agent set and cannot
  do this.
* ``step(actions)``: ``actions[agent]`` a batch with one row per env; rows of inactive agents are
  ignored (they may be absent from the dict only if the agent is inactive in every env). Every
  env's actions are checked before any env steps, so a rejected batch changes no env.
* Autoreset (``NEXT_STEP``, Gymnasium's default): an env whose episode ended in a step is reset by
  the next ``step``, which ignores its actions and returns its new first observation with zero
  rewards; ``reset(seed=s)`` seeds env ``i`` with ``s + i``.

``mode="sync"`` steps the envs in this process one after another; ``mode="async"`` runs each in a
spawned subprocess of its own (``threads`` torch threads each). The envs come from ``env_fns``
(picklable for ``async``: e.g. ``functools.partial(hydra_env.parallel_env, preset="churn")``).
"""

from __future__ import annotations

import multiprocessing as mp
import traceback
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array

from hydra_env.core.checks import is_int
from hydra_env.env.spaces import zero_sample

__all__ = ["ParallelVectorEnv"]

MODES = ("sync", "async")


def _row(batch: Any, i: int) -> Any:
    """Row ``i`` of a batched action array (a fresh array: the env never sees the caller's buffer)."""
    row = np.asarray(batch)[i]
    return row.copy() if isinstance(row, np.ndarray) else row  # a numpy scalar for a Discrete agent


class _Local:
    """An env in this process, answering the same calls as a subprocess worker."""

    def __init__(self, fn: Callable[[], Any], threads: int | None) -> None:
        if threads is not None:
            import torch

            torch.set_num_threads(threads)
        self.env = fn()

    def call(self, name: str, *args: Any) -> Any:
        return _dispatch(self.env, name, args)

    def close(self) -> None:
        self.env.close()


def _dispatch(env: Any, name: str, args: tuple) -> Any:
    """Run one command on ``env``: what a worker (local or in a subprocess) answers."""
    if name == "reset":
        seed, options = args
        return (*env.reset(seed=seed, options=options), list(env.agents))
    if name == "check":
        env.check_actions(args[0])
        return None
    if name == "step":
        return (*env.step(args[0]), list(env.agents))
    if name == "spaces":
        return (list(env.possible_agents), {a: env.observation_space(a) for a in env.possible_agents},
                {a: env.action_space(a) for a in env.possible_agents}, dict(env.metadata))
    if name == "agents":
        return list(env.agents)
    raise ValueError(f"unknown command {name!r}")


def _worker(fn: Callable[[], Any], threads: int, conn: Any) -> None:
    """A subprocess: build the env, then answer commands until ``close`` (errors travel back)."""
    import torch

    torch.set_num_threads(threads)
    try:
        env = fn()
        conn.send(("ok", None))
    except Exception as e:  # noqa: BLE001  (the parent re-raises it)
        conn.send(("error", (type(e).__name__, str(e), traceback.format_exc())))
        return
    while True:
        name, args = conn.recv()
        if name == "close":
            env.close()
            conn.send(("ok", None))
            return
        try:
            conn.send(("ok", _dispatch(env, name, args)))
        except Exception as e:  # noqa: BLE001
            conn.send(("error", (type(e).__name__, str(e), traceback.format_exc())))


_ERRORS = {"ValueError": ValueError, "RuntimeError": RuntimeError, "KeyError": KeyError, "TypeError": TypeError}


class _Remote:
    """An env in a spawned subprocess (``_worker``); its errors are re-raised here with their type."""

    def __init__(self, fn: Callable[[], Any], threads: int) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker, args=(fn, threads, child), daemon=True)
        self.proc.start()
        child.close()
        self._answer()

    def _answer(self) -> Any:
        status, value = self.conn.recv()
        if status == "error":
            kind, msg, trace = value
            raise _ERRORS.get(kind, RuntimeError)(msg if kind in _ERRORS else f"{kind}: {msg}\n{trace}")
        return value

    def call(self, name: str, *args: Any) -> Any:
        self.conn.send((name, args))
        return self._answer()

    def close(self) -> None:
        if self.proc.is_alive():
            try:
                self.call("close")
            except (EOFError, BrokenPipeError, OSError):
                pass
        self.proc.join(timeout=10)
        if self.proc.is_alive():
            self.proc.kill()


class ParallelVectorEnv:
    """``len(env_fns)`` hydra-env parallel envs as one batched env (module docstring)."""

    _add_info = VectorEnv._add_info  # Gymnasium's batched-infos layout (it reads only num_envs)

    def __init__(self, env_fns: Sequence[Callable[[], Any]], mode: str = "sync", threads: int | None = None) -> None:
        if isinstance(env_fns, (str, bytes)) or not isinstance(env_fns, Sequence) or not env_fns:
            raise ValueError(f"ParallelVectorEnv: env_fns must be a non-empty sequence of env factories; got {env_fns!r}")
        if not all(callable(f) for f in env_fns):
            raise ValueError("ParallelVectorEnv: every entry of env_fns must be a callable returning an env")
        if mode not in MODES:
            raise ValueError(f"ParallelVectorEnv: mode must be one of {list(MODES)}; got {mode!r}")
        if threads is not None and (not is_int(threads) or threads < 1):
            raise ValueError(f"ParallelVectorEnv: threads must be an int >= 1 or None; got {threads!r}")
        self.mode = mode
        self.num_envs = len(env_fns)
        self.closed = False
        self._workers: list[Any] = []
        try:
            for fn in env_fns:
                self._workers.append(_Local(fn, threads) if mode == "sync" else _Remote(fn, threads or 1))
            described = [w.call("spaces") for w in self._workers]
        except BaseException:
            self.close()
            raise
        agents, obs_spaces, act_spaces, metadata = described[0]
        for i, d in enumerate(described[1:], 1):
            if d[0] != agents or d[1] != obs_spaces or d[2] != act_spaces:
                self.close()
                raise ValueError(f"ParallelVectorEnv: env {i} has other possible agents or spaces than env 0")
        self.possible_agents: list[str] = agents
        self.metadata = {**metadata, "autoreset_mode": "NextStep"}
        self._obs_spaces: dict[str, spaces.Space] = obs_spaces
        self._act_spaces: dict[str, spaces.Space] = act_spaces
        self._batched_obs = {a: batch_space(s, self.num_envs) for a, s in obs_spaces.items()}
        self._zero = {a: zero_sample(s) for a, s in obs_spaces.items()}
        self._agents: list[list[str]] = [[] for _ in range(self.num_envs)]
        self._needs_reset = [True] * self.num_envs
        self._was_reset = False

    # -- spaces -----------------------------------------------------------------------------
    def single_observation_space(self, agent: str) -> spaces.Space:
        """One env's observation space of ``agent``."""
        return self._obs_spaces[self._known(agent)]

    def single_action_space(self, agent: str) -> spaces.Space:
        """One env's action space of ``agent``."""
        return self._act_spaces[self._known(agent)]

    def observation_space(self, agent: str) -> spaces.Space:
        """``agent``'s observation space batched over the envs."""
        return self._batched_obs[self._known(agent)]

    def action_space(self, agent: str) -> spaces.Space:
        """``agent``'s action space batched over the envs."""
        return batch_space(self._act_spaces[self._known(agent)], self.num_envs)

    def _known(self, agent: str) -> str:
        if agent not in self._obs_spaces:
            raise KeyError(f"unknown agent {agent!r}; possible agents are {self.possible_agents}")
        return agent

    @property
    def active(self) -> dict[str, np.ndarray]:
        """``(num_envs,)`` bool per possible agent: live in each env now (a fresh array)."""
        return {a: np.array([a in live for live in self._agents]) for a in self.possible_agents}

    @property
    def agents(self) -> list[str]:
        """The possible agents live in at least one env."""
        return [a for a in self.possible_agents if any(a in live for live in self._agents)]

    # -- api --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Reset every env (env ``i`` with ``seed + i``); batched observations and infos."""
        if seed is not None and not is_int(seed):
            raise ValueError(f"ParallelVectorEnv.reset: seed must be an int or None; got {seed!r}")
        results = [w.call("reset", None if seed is None else int(seed) + i, options)
                   for i, w in enumerate(self._workers)]
        self._agents = [r[2] for r in results]
        self._needs_reset = [False] * self.num_envs
        self._was_reset = True
        return self._batch_obs([r[0] for r in results]), self._batch_infos([r[1] for r in results])

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """Step every env with its row of ``actions`` (module docstring); envs that ended reset."""
        if self.closed:
            raise RuntimeError("step() called on a closed ParallelVectorEnv")
        if not self._was_reset:
            raise RuntimeError("step() called before reset(); call reset() first")
        per_env = self._split(actions)
        for i, (w, a) in enumerate(zip(self._workers, per_env)):  # every env checked before any steps
            if a is not None:
                try:
                    w.call("check", a)
                except (ValueError, RuntimeError, KeyError) as e:
                    raise type(e)(f"env {i}: {e}") from None
        obs, rewards, terms, truncs, infos = [], [], [], [], []
        for i, (w, a) in enumerate(zip(self._workers, per_env)):
            if a is None:  # ended in the previous step: reset now (NEXT_STEP), its actions ignored
                o, inf, live = w.call("reset", None, None)
                r, te, tr = {}, {}, {}
                self._needs_reset[i] = False
            else:
                o, r, te, tr, inf, live = w.call("step", a)
                self._needs_reset[i] = not live
            self._agents[i] = live
            obs.append(o)
            rewards.append(r)
            terms.append(te)
            truncs.append(tr)
            infos.append(inf)
        return (self._batch_obs(obs), self._batch_numbers(rewards, np.float64),
                self._batch_numbers(terms, np.bool_), self._batch_numbers(truncs, np.bool_), self._batch_infos(infos))

    def _split(self, actions: Mapping[str, Any]) -> list[dict[str, Any] | None]:
        """Each env's action dict (its live agents' rows), None for an env to reset."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: batch of actions}}; got {type(actions).__name__}")
        unknown = sorted(str(a) for a in actions if a not in self._obs_spaces)
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; possible agents are {self.possible_agents}")
        for agent, batch in actions.items():
            shape = np.shape(batch) if not isinstance(batch, Mapping) else None
            if not shape or shape[0] != self.num_envs:
                raise ValueError(f"actions[{agent!r}] must be an array with one row per env ({self.num_envs}); got "
                                 f"{'a dict' if shape is None else f'shape {shape}'}")
        out: list[dict[str, Any] | None] = []
        for i, live in enumerate(self._agents):
            if self._needs_reset[i]:
                out.append(None)
                continue
            missing = [a for a in live if a not in actions]
            if missing:
                raise ValueError(f"env {i}: missing the actions of live agents {missing}")
            out.append({a: _row(actions[a], i) for a in live})
        return out

    # -- batching ---------------------------------------------------------------------------
    def _batch_obs(self, per_env: list[Mapping[str, Any]]) -> dict[str, Any]:
        out = {}
        for a in self.possible_agents:
            space = self._obs_spaces[a]
            items = [o[a] if a in o else self._zero[a] for o in per_env]
            out[a] = concatenate(space, items, create_empty_array(space, self.num_envs, fn=np.zeros))
        return out

    def _batch_numbers(self, per_env: list[Mapping[str, Any]], dtype: type) -> dict[str, np.ndarray]:
        return {a: np.array([d.get(a, 0) for d in per_env], dtype=dtype) for a in self.possible_agents}

    def _batch_infos(self, per_env: list[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for a in self.possible_agents:
            batched: dict[str, Any] = {}
            for i, d in enumerate(per_env):
                if a in d:
                    batched = self._add_info(batched, d[a], i)
            out[a] = batched
        return out

    def close(self) -> None:
        """Close every env (and stop the subprocesses)."""
        for w in getattr(self, "_workers", []):
            try:
                w.close()
            except Exception:  # noqa: BLE001  (closing the rest matters more)
                pass
        self._workers = []
        self.closed = True

    def __del__(self) -> None:
        if not getattr(self, "closed", True):
            self.close()
