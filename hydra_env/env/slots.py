"""Slot bookkeeping: a fixed number of slots, each holding at most one live collaborator.

Trainers that need a constant agent set (TorchRL, SuperSuit, a single-agent router) see slots
instead of the env's fresh per-episode ids. A collaborator keeps its slot for its whole stay; a
newcomer takes the lowest free slot; when every slot is taken, newcomers wait ("overflow": the
wrappers route them DROP) until one frees. :class:`SlotAssigner` is shared by the wrappers and by
routers that act on the plain env, so both see the same slot of the same agent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from hydra_env.env.types import EGO

__all__ = ["SlotAssigner", "SlotState"]


@dataclass(frozen=True)
class SlotState:
    """Slots after one update: occupant id per slot (``None`` = empty), whether the occupant arrived
    in this update (``fresh``), frames it has been in its slot (``age``, 0 on arrival) and the live
    collaborators without a slot (``overflow``, in arrival order)."""

    occupants: tuple[str | None, ...]
    fresh: tuple[bool, ...]
    age: tuple[int, ...]
    overflow: tuple[str, ...]

    def slot_of(self, agent: str) -> int | None:
        """The slot holding ``agent``, or None."""
        try:
            return self.occupants.index(agent)
        except ValueError:
            return None


class SlotAssigner:
    """Maps live collaborator ids to ``slots`` fixed slots, stable over each agent's stay."""

    def __init__(self, slots: int) -> None:
        if not isinstance(slots, int) or isinstance(slots, bool) or slots < 1:
            raise ValueError(f"slots must be an int >= 1; got {slots!r}")
        self.slots = slots
        self.reset()

    def reset(self) -> None:
        """Empty every slot (call at the start of each episode)."""
        self._occupants: list[str | None] = [None] * self.slots
        self._joined: list[int] = [0] * self.slots
        self._updates = 0
        self.state = SlotState((None,) * self.slots, (False,) * self.slots, (0,) * self.slots, ())

    def update(self, live: Sequence[str]) -> SlotState:
        """Assign slots for this frame's live collaborators (in the env's order; ``ego`` is ignored)."""
        live = [a for a in live if a != EGO]
        if len(set(live)) != len(live):
            raise ValueError(f"live collaborators must be distinct; got {list(live)}")
        present = set(live)
        for i, a in enumerate(self._occupants):
            if a is not None and a not in present:
                self._occupants[i] = None
        fresh = [False] * self.slots
        seated = {a for a in self._occupants if a is not None}
        overflow = []
        for a in live:
            if a in seated:
                continue
            try:
                i = self._occupants.index(None)
            except ValueError:
                overflow.append(a)
                continue
            self._occupants[i] = a
            self._joined[i] = self._updates
            fresh[i] = True
            seated.add(a)
        age = tuple(self._updates - j if a is not None else 0 for a, j in zip(self._occupants, self._joined))
        self._updates += 1
        self.state = SlotState(tuple(self._occupants), tuple(fresh), age, tuple(overflow))
        return self.state
