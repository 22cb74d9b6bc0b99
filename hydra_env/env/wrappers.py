"""`FixedSlots`: the env with a constant agent set, for trainers that cannot handle churn.

Agents are ``ego`` and ``slot_0 .. slot_{N-1}``, all present for the whole episode. A slot holds
one live collaborator at a time (:class:`hydra_env.env.slots.SlotAssigner`: stable over its stay,
lowest free slot on arrival); its observation is the collaborator's plus ``active`` and ``fresh``
flags (``MultiBinary(1)`` each). An empty slot observes zeros with ``action_mask = [1, 0, 0]``:
only DROP (or no action at all); LATE or INTERMEDIATE for it raise ``ValueError``, as does any
route that is not an int in 0..2 (a bool or a float is refused). Collaborators beyond ``slots`` wait
unslotted and are routed DROP (listed in ``infos["ego"]["unslotted"]``). Every agent gets the
team reward; nobody terminates: the episode ends with ``truncations`` True for all.

``numeric_infos=True`` keeps only fixed-shape numbers in the infos, the same keys at reset and at
every step (ego: ``ap`` = total AP at the reward IoU, ``reward_defined``, ``unslotted`` count;
slots: ``active``), which is what TorchRL's ``PettingZooWrapper`` can stack into tensors.
The ego's ``action_mask`` is the env's: one flat ``MultiBinary(5)`` numpy vector over the
concatenated choices of its ``MultiDiscrete([3, 2])`` action (TorchRL's and PettingZoo's
convention; its action space's ``sample(mask=...)`` takes it). For TorchRL: ``FixedSlots(env, 4, numeric_infos=True)``.

The name is the env's with the slot count before its version (``hydra_fixed4_v0``);
``state()`` / ``state_space`` are the env's global state (its layout:
:mod:`hydra_env.env.state`; rows by collaborator id, not by slot).

Observations and infos are fresh copies (as the env's are): modifying them changes nothing.
``step`` before the first ``reset`` raises ``RuntimeError``; a rejected ``step`` changes nothing.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from hydra_env.core.checks import is_int
from hydra_env.env.slots import SlotAssigner, SlotState
from hydra_env.env.spaces import copy_tree, zero_sample
from hydra_env.env.types import EGO, Route

__all__ = ["FixedSlots", "fixed_slots_name", "slot_name"]

_DROP_ONLY = np.eye(len(Route), dtype=np.int8)[Route.DROP]
"""The action mask of an empty slot: only DROP."""


def slot_name(i: int) -> str:
    """The agent id of slot ``i``."""
    return f"slot_{i}"


def _drop_only(routes: int) -> np.ndarray:
    """The action mask of an empty slot among ``routes`` routes: only DROP."""
    return np.eye(routes, dtype=np.int8)[Route.DROP]


def _route(name: str, value: Any, routes: int = len(Route)) -> int:
    """A slot's route: an int (python, numpy, or a one-element integer array / tensor) in
    0..routes-1 (0..2 without codec routes). Bools and floats are refused rather than coerced
    (``True`` is not LATE, ``1.0`` not an int)."""
    v = value
    if hasattr(v, "shape") and np.size(v) == 1 and not isinstance(v, np.generic):  # ndarray or tensor
        arr = np.asarray(v.detach().cpu() if hasattr(v, "detach") else v)
        v = arr.reshape(()).item() if np.issubdtype(arr.dtype, np.integer) else value
    if not is_int(v) or not 0 <= v < routes:
        extra = f" or 3..{routes - 1} (INTERMEDIATE through a codec)" if routes > len(Route) else ""
        raise ValueError(f"{name}: route must be 0 (DROP), 1 (LATE) or 2 (INTERMEDIATE){extra}; got {value!r}")
    return int(v)


def fixed_slots_name(name: str, slots: int) -> str:
    """``name`` with ``_fixed{slots}`` before its ``_vN`` suffix (``hydra_v0`` -> ``hydra_fixed4_v0``),
    so the wrapped env's name keeps PettingZoo's version suffix; appended when there is none."""
    match = re.fullmatch(r"(.*)(_v\d+)", name)
    return f"{match[1]}_fixed{slots}{match[2]}" if match else f"{name}_fixed{slots}"


class FixedSlots(ParallelEnv):
    """Wrap a :class:`~hydra_env.env.parallel_env.HydraParallelEnv` (see the module docstring)."""

    def __init__(self, env: Any, slots: int = 4, numeric_infos: bool = False) -> None:
        if not isinstance(numeric_infos, (bool, np.bool_)):
            raise ValueError(f"FixedSlots: numeric_infos must be a bool; got {numeric_infos!r}")
        self.env = env
        self.numeric_infos = bool(numeric_infos)
        self.assigner = SlotAssigner(slots)
        self.slots = slots
        self.metadata = {**env.metadata, "name": fixed_slots_name(env.metadata.get("name", "hydra_v0"), slots)}
        self.render_mode = env.render_mode
        self.possible_agents = [EGO, *(slot_name(i) for i in range(slots))]
        self.agents: list[str] = []
        self._was_reset = False
        collab = next(a for a in env.possible_agents if a != EGO)
        base = env.observation_space(collab)
        self._slot_obs_space = spaces.Dict({**base.spaces, "active": spaces.MultiBinary(1),
                                            "fresh": spaces.MultiBinary(1)})
        self._slot_act_space = env.action_space(collab)
        self._ego_obs_space = env.observation_space(EGO)
        self._routes = int(self._slot_act_space.n)
        self._empty = {**zero_sample(base), "action_mask": _drop_only(self._routes),
                       "active": np.zeros(1, dtype=np.int8), "fresh": np.zeros(1, dtype=np.int8)}

    # -- spaces -----------------------------------------------------------------------------
    def observation_space(self, agent: str) -> spaces.Space:
        if agent == EGO:
            return self._ego_obs_space
        self._check_agent(agent)
        return self._slot_obs_space

    def action_space(self, agent: str) -> spaces.Space:
        if agent == EGO:
            return self.env.action_space(EGO)
        self._check_agent(agent)
        return self._slot_act_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise KeyError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    @property
    def state_space(self) -> spaces.Box:
        """The wrapped env's global-state ``Box`` (:mod:`hydra_env.env.state`)."""
        return self.env.state_space

    def state(self) -> np.ndarray:
        """The wrapped env's global state of the frame last observed (a fresh array)."""
        return self.env.state()

    @property
    def state_slots(self) -> SlotState:
        """Current occupant, freshness and age of every slot."""
        return self.assigner.state

    # -- api --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)  # validates before changing anything
        self.assigner.reset()
        state = self.assigner.update(self.env.agents)
        self.agents = list(self.possible_agents)
        self._was_reset = True
        return self._slot_obs(obs, state), self._slot_infos(infos, state, None)

    def check_actions(self, actions: Mapping[str, Any]) -> None:
        """Raise what :meth:`step` would raise for ``actions``, changing nothing."""
        if not self._was_reset:
            raise RuntimeError("step() called before the first reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        self.env.check_actions(self._underlying_actions(actions))

    def step(self, actions: Mapping[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self._was_reset:
            raise RuntimeError("step() called before the first reset(); call reset() first")
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset()")
        under = self._underlying_actions(actions)  # raises before any change
        obs, rewards, _, _, infos = self.env.step(under)
        team = float(rewards.get(EGO, 0.0))
        done = not self.env.agents
        state = self.assigner.state if done else self.assigner.update(self.env.agents)
        out_obs = self._slot_obs(obs, state)
        out_infos = self._slot_infos(infos, state, infos.get(EGO, {}))
        rewards_out = dict.fromkeys(self.agents, team)
        terminations = dict.fromkeys(self.agents, False)
        truncations = dict.fromkeys(self.agents, done)
        if done:
            self.agents = []
        return out_obs, rewards_out, terminations, truncations, out_infos

    def _underlying_actions(self, actions: Mapping[str, Any]) -> dict[str, Any]:
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict {{agent: action}}; got {type(actions).__name__}")
        unknown = sorted(str(a) for a in actions if a not in self.possible_agents)
        if unknown:
            raise ValueError(f"actions for unknown agents {unknown}; agents are {self.possible_agents}")
        if EGO not in actions:
            raise ValueError("missing the ego's action [alignment, smoothing]")
        state = self.assigner.state
        under: dict[str, Any] = {EGO: actions[EGO]}
        for i, occupant in enumerate(state.occupants):
            name = slot_name(i)
            if name not in actions:
                if occupant is not None:
                    raise ValueError(f"missing the action of {name} (holds {occupant})")
                continue
            route = _route(name, actions[name], self._routes)
            if occupant is None and route != Route.DROP:
                raise ValueError(f"{name}: the slot is empty (action_mask [1, 0, 0]): its route must be 0 (DROP); "
                                 f"got {actions[name]!r}")
            if occupant is not None:
                under[occupant] = route
        for a in state.overflow:
            under[a] = int(Route.DROP)
        return under

    def _slot_obs(self, obs: Mapping[str, Any], state: SlotState) -> dict[str, Any]:
        """Per-slot observations built from the env's (fresh) ones; empty slots get copies of zeros."""
        out: dict[str, Any] = {EGO: obs[EGO]}
        for i, occupant in enumerate(state.occupants):
            if occupant is None:
                out[slot_name(i)] = copy_tree(self._empty)
            else:
                out[slot_name(i)] = {**obs[occupant], "active": np.ones(1, dtype=np.int8),
                                     "fresh": np.array([int(state.fresh[i])], dtype=np.int8)}
        return out

    def _slot_infos(self, infos: Mapping[str, Any], state: SlotState, ego_step: Mapping[str, Any] | None) -> dict:
        if self.numeric_infos:
            return self._numeric_infos(state, ego_step)
        out: dict[str, Any] = {EGO: {**infos.get(EGO, {}), "slots": list(state.occupants),
                                     "unslotted": list(state.overflow)}}
        if ego_step is not None:
            out[EGO].update(ego_step)
        for i, occupant in enumerate(state.occupants):
            out[slot_name(i)] = {"agent": occupant, **(infos.get(occupant, {}) if occupant is not None else {})}
        return out

    def _numeric_infos(self, state: SlotState, ego_step: Mapping[str, Any] | None) -> dict:
        step = ego_step or {}
        iou = f"{self.env.config.reward_iou:g}"
        ap = step.get("ap", {}).get(iou, {}).get("total") if step.get("reward_defined") else None
        out: dict[str, Any] = {EGO: {"ap": np.float32(ap if ap is not None else 0.0),
                                     "reward_defined": np.float32(bool(step.get("reward_defined", False))),
                                     "unslotted": np.float32(len(state.overflow))}}
        for i, occupant in enumerate(state.occupants):
            out[slot_name(i)] = {"active": np.float32(occupant is not None)}
        return out

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()
