"""Snapshot and restore of a ``HydraParallelEnv``'s episode: try actions from a frame, then go back.

:func:`snapshot` copies every piece of the env's *mutable episode state* into an
:class:`EnvSnapshot`; :func:`restore` puts copies of it back, so one snapshot can be restored any
number of times. After ``restore(env, snap)``, stepping with actions ``A`` gives exactly (bit for
bit: observations, rewards, terminations, truncations, infos, ``env.last``, the episode's AP in
``env.accumulator``, the links' draws and totals, later arrivals and pose-noise draws) what stepping
with ``A`` from the moment of the snapshot would have given. Search-based policies use it (the
``oracle`` bench row, :mod:`policies.oracle`); ``env.snapshot()`` / ``env.restore(snap)`` delegate here.

What is captured (:data:`CAPTURED`, one copier each): the env's generator ``_rng`` (with its
``SeedSequence`` spawn count: churn spawns each arrival's noise generator from it), the episode's
position (``_sequence``, ``_start``, ``_step``, ``_was_reset``), ``agents``, the reported poses,
the last observations, privileged infos and state vector, ``last``, the churn's live collaborators
(their pose-noise processes and generators) and id counters, the pose filters, the accumulator,
the links (their generator, burst states, reports and totals) and the generators of every action
and observation space. What is shared, not copied (:data:`SHARED`): the config, the frame source,
the message cache (a pure memo of what a frame's messages and fusions are: sharing it is right, and
a trial's entries serve the real step), the pipeline (no state), the spaces' definitions, the
global-state layout and the render viewer. :func:`unknown_attributes` lists any attribute of the env
(or its churn) in neither list, and ``tests/test_oracle.py`` fails on one, so new state cannot escape
a snapshot silently.

A snapshot holds the wrapped env's state only (``env.unwrapped``): a wrapper's own state is not in it.

**Cost** (latent preset, 3 collaborators, ``observe_features`` off, measured on 2 shared cores):
a snapshot is about 1.9 ms and 68 kB, a restore 1.8 ms (``docs/benchmarks.md``, the oracle row).
Observations' read-only arrays (views of the message cache, e.g. ``features``) are shared, not
copied: the env never writes them, and only rebinds ``_last_obs``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from gymnasium import spaces

Env = Any
"""A ``HydraParallelEnv`` or a wrapper of one (not imported: the env's own ``snapshot`` method imports
this module, and imports never form a cycle, ``docs/design.md``)."""

__all__ = ["CAPTURED", "CHURN_CAPTURED", "CHURN_SHARED", "PARTLY_CAPTURED", "SHARED", "EnvSnapshot", "restore",
           "snapshot", "snapshot_bytes", "unknown_attributes"]


def _same(value: Any) -> Any:
    """An immutable value (int, bool, str) as it is."""
    return value


def _deep(value: Any) -> Any:
    """A deep copy (small objects of plain data, arrays and generators)."""
    return copy.deepcopy(value)


def _poses(value: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Copies of a dict of pose arrays."""
    return {a: p.copy() for a, p in value.items()}


def _array_or_none(value: np.ndarray | None) -> np.ndarray | None:
    """A copy of an array, or None."""
    return None if value is None else value.copy()


def _tree(value: Any) -> Any:
    """Dicts and lists rebuilt, writeable arrays copied, read-only arrays (views of the message cache
    the env never writes) shared, other leaves deep-copied."""
    if isinstance(value, np.ndarray):
        return value if not value.flags.writeable else value.copy()
    if isinstance(value, dict):
        return {k: _tree(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_tree(v) for v in value]
    if isinstance(value, tuple):
        return tuple(_tree(v) for v in value)
    return copy.deepcopy(value)


def _step_result(value: Any) -> Any:
    """``env.last`` (a StepResult or None) with its dicts rebuilt and its comm record copied; its
    read-only arrays and frozen boxes are shared (the env replaces ``last``, never writes it)."""
    if value is None:
        return None
    dicts = {f.name: _tree(getattr(value, f.name)) for f in fields(value) if isinstance(getattr(value, f.name), dict)}
    return replace(value, **dicts, comm=copy.deepcopy(value.comm))


def _links(value: Any) -> Any:
    """The env's links (or None) deep-copied, their frozen config shared."""
    return None if value is None else copy.deepcopy(value, {id(value.config): value.config})


CAPTURED: dict[str, Callable[[Any], Any]] = {
    "_rng": _deep,
    "_sequence": _same,
    "_start": _same,
    "_step": _same,
    "_was_reset": _same,
    "agents": list,
    "_reported": _poses,
    "_last_obs": _tree,
    "_last_privileged": _deep,
    "_state_cache": _array_or_none,
    "last": _step_result,
    "pose_filters": _deep,
    "accumulator": _deep,
    "links": _links,
}
"""The env attributes a snapshot copies, each with its copier (also applied on restore). ``churn``,
``_act_spaces`` and ``_obs_spaces`` are captured in part: see :data:`CHURN_CAPTURED` and the spaces'
generators (:func:`_space_rngs`)."""

PARTLY_CAPTURED: tuple[str, ...] = ("churn", "_act_spaces", "_obs_spaces")
"""Env attributes whose mutable parts only are captured: the churn's live collaborators and counters,
the spaces' generators (their definitions are shared)."""

SHARED: tuple[str, ...] = ("config", "render_mode", "source", "messages", "ego_domain", "possible_agents",
                           "global_state", "pipeline", "route_codecs", "_viewer", "_has_attackers")
"""Env attributes a snapshot shares: immutable during an episode (config, source, ids, the state
layout, the stateless pipeline, the extra routes' codecs, whether the config has liars), a pure memo
(the message cache) or not episode state (the viewer). A name here need not be on every version of the env."""

CHURN_CAPTURED: tuple[str, ...] = ("live", "next_id", "failed_joins")
"""The churn's mutable state: live collaborators (deep-copied: their pose-noise generators) and counters."""

CHURN_SHARED: tuple[str, ...] = ("config", "comm_range", "pool", "ego", "model_info")
"""The churn's fixed parts (``model_info`` is a bound method of the message cache: never copied)."""


SpaceRng = tuple[np.random.Generator, dict[str, Any]] | None
"""A space's generator and its bit generator's state at the snapshot (None: never seeded or used)."""


@dataclass(frozen=True)
class EnvSnapshot:
    """Copies of an env's mutable episode state (module docstring); restore with :func:`restore`."""

    env_state: dict[str, Any]  # CAPTURED attribute -> its copy
    churn_state: dict[str, Any]  # CHURN_CAPTURED attribute -> its copy
    space_rngs: dict[str, tuple[SpaceRng, ...]]  # "act:<agent>" / "obs:<agent>" -> each subspace's generator


def _subspaces(space: spaces.Space) -> Iterator[spaces.Space]:
    """``space`` and every space inside it, depth first in a fixed order (each has its own generator)."""
    yield space
    inner = getattr(space, "spaces", None)
    children = list(inner.values()) if isinstance(inner, dict) else list(inner) if isinstance(inner, tuple) else []
    children += [getattr(space, n) for n in ("feature_space", "node_space", "edge_space")
                 if isinstance(getattr(space, n, None), spaces.Space)]
    for child in children:
        yield from _subspaces(child)


def _space_rngs(env: Env) -> dict[str, tuple[SpaceRng, ...]]:
    """Every action and observation space's generator with its state (cheap: no copy of the generator)."""
    out = {}
    for kind, table in (("act", env._act_spaces), ("obs", env._obs_spaces)):
        for agent, space in table.items():
            out[f"{kind}:{agent}"] = tuple(None if s._np_random is None else (s._np_random, s._np_random.bit_generator.state)
                                           for s in _subspaces(space))
    return out


def _put_space_rngs(env: Env, rngs: dict[str, tuple[SpaceRng, ...]]) -> None:
    """Give every space back its generator of the snapshot, rewound to the state it had then (a
    reset(seed) since then may have replaced it; spaces never spawn, so the state is all there is)."""
    for kind, table in (("act", env._act_spaces), ("obs", env._obs_spaces)):
        for agent, space in table.items():
            for s, saved in zip(_subspaces(space), rngs[f"{kind}:{agent}"], strict=True):
                if saved is None:
                    s._np_random = None
                else:
                    saved[0].bit_generator.state = saved[1]
                    s._np_random = saved[0]


def unknown_attributes(env: Env) -> list[str]:
    """Attributes of ``env`` (and of its churn) that neither a snapshot captures nor the lists of shared
    ones name: each is state a snapshot would miss (the guard ``tests/test_oracle.py`` runs)."""
    env = env.unwrapped
    known = {*CAPTURED, *PARTLY_CAPTURED, *SHARED}
    churn_known = {*CHURN_CAPTURED, *CHURN_SHARED}
    return sorted([a for a in vars(env) if a not in known] + [f"churn.{a}" for a in vars(env.churn) if a not in churn_known])


def snapshot(env: Env) -> EnvSnapshot:
    """Copies of ``env``'s mutable episode state (``env.unwrapped`` if given a wrapper)."""
    env = env.unwrapped
    state = {name: copier(getattr(env, name)) for name, copier in CAPTURED.items()}
    churn = {name: copy.deepcopy(getattr(env.churn, name)) for name in CHURN_CAPTURED}
    return EnvSnapshot(state, churn, _space_rngs(env))


def restore(env: Env, snap: EnvSnapshot) -> None:
    """Put copies of ``snap``'s state into ``env`` (``env.unwrapped`` if a wrapper); ``snap`` stays reusable."""
    env = env.unwrapped
    for name, copier in CAPTURED.items():
        setattr(env, name, copier(snap.env_state[name]))
    for name in CHURN_CAPTURED:
        setattr(env.churn, name, copy.deepcopy(snap.churn_state[name]))
    _put_space_rngs(env, snap.space_rngs)


def snapshot_bytes(snap: EnvSnapshot) -> int:
    """The bytes a snapshot holds of its own, roughly: its pickle, without what it shares with the env
    (read-only observation arrays, the spaces' generators: their states are counted)."""
    import pickle

    shared = {k: v for k, v in snap.env_state.items() if k != "_last_obs"}
    own_obs = _own_arrays(snap.env_state["_last_obs"])
    states = [None if r is None else r[1] for rngs in snap.space_rngs.values() for r in rngs]  # generators: shared
    return len(pickle.dumps((shared, snap.churn_state, states), protocol=pickle.HIGHEST_PROTOCOL)) + own_obs


def _own_arrays(value: Any) -> int:
    """Bytes of the writeable arrays in an observation tree (the read-only ones are shared views)."""
    if isinstance(value, np.ndarray):
        return value.nbytes if value.flags.writeable else 0
    if isinstance(value, dict):
        return sum(_own_arrays(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(_own_arrays(v) for v in value)
    return 0
