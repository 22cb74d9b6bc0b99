"""The env's global state (``state()`` / ``state_space``): one fixed-shape vector for centralised critics.

Layout (``float32``, every value in [0, 1], shape ``(len(EGO_STATE_FEATURES) + max_agents *
len(SLOT_FEATURES),)``, 243 with the default 16 agents): first the ego block
:data:`EGO_STATE_FEATURES` (its box count / ``max_boxes``, live collaborators / ``max_agents``, the
step / the episode's last step), then one row of
:data:`~hydra_env.env.router_features.SLOT_FEATURES` per collaborator id of ``possible_agents``
(``cav_000``, ``cav_001``, ... in that order; row ``i`` is the agent
``possible_agents[i + 1]``), the summary of its observation that learned routers read (counts,
mean scores, agreement of its boxes with the ego's local decoding of its map, distance, claimed
architecture, ``fresh`` = joined this step, ``age`` = steps since it joined); all zeros for an id
that is not live. Everything comes from observations: nothing privileged (a critic that wants the
truth reads ``infos``). :attr:`GlobalState.columns` names every entry.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from hydra_env.env.router_features import SLOT_FEATURES, slot_features
from hydra_env.env.types import EGO, Collaborator

__all__ = ["EGO_STATE_FEATURES", "GlobalState"]

EGO_STATE_FEATURES: tuple[str, ...] = ("ego_count", "live_fraction", "progress")
"""Names of the ego block of the state (its first entries)."""


class GlobalState:
    """Builds the state vector of one frame (module docstring) for a fixed id pool."""

    def __init__(self, possible_agents: Sequence[str], max_boxes: int, max_agents: int, comm_range: float,
                 frames_per_episode: int) -> None:
        self.pool = tuple(a for a in possible_agents if a != EGO)
        self.max_boxes, self.max_agents = max_boxes, max_agents
        self.comm_range, self.last_step = comm_range, max(frames_per_episode - 1, 1)
        size = len(EGO_STATE_FEATURES) + len(self.pool) * len(SLOT_FEATURES)
        self.space = spaces.Box(0.0, 1.0, (size,), np.float32)
        self._row = {a: len(EGO_STATE_FEATURES) + i * len(SLOT_FEATURES) for i, a in enumerate(self.pool)}

    @property
    def columns(self) -> tuple[str, ...]:
        """The name of every entry: the ego block, then ``"<agent id>.<slot feature>"`` per id."""
        return (*EGO_STATE_FEATURES, *(f"{a}.{f}" for a in self.pool for f in SLOT_FEATURES))

    def build(self, observations: Mapping[str, Mapping[str, Any]], live: Mapping[str, Collaborator],
              step: int) -> np.ndarray:
        """The state of the frame whose ``observations`` the live agents got, at episode ``step``."""
        state = np.zeros(self.space.shape, dtype=np.float32)
        ego_count = int(np.asarray(observations[EGO]["detections_mask"]).sum())
        state[:len(EGO_STATE_FEATURES)] = (ego_count / self.max_boxes, len(live) / self.max_agents,
                                           step / self.last_step)
        width = len(SLOT_FEATURES)
        for a, c in live.items():
            row = self._row[a]
            state[row:row + width] = slot_features(observations[a], fresh=c.joined_step == step,
                                                   age=step - c.joined_step, max_boxes=self.max_boxes,
                                                   comm_range=self.comm_range)
        return np.clip(state, 0.0, 1.0)
