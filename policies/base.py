"""The FusionPolicy protocol: what a fusion strategy implements to run in the benchmark.

A policy is reset with the env at the start of each episode and maps the live agents'
observations to actions: a route per collaborator (``0 DROP, 1 LATE, 2 INTERMEDIATE``) and the
ego's ``[alignment, smoothing]``. Policies see observations only: the runner hands them infos
through :func:`public_infos`, which strips the privileged ``truth`` entries.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hydra_env import EGO, Alignment, Route, public_infos

__all__ = ["EGO", "FusionPolicy", "RoutePolicy", "public_infos"]


@runtime_checkable
class FusionPolicy(Protocol):
    """``reset(env)`` then ``act(observations, infos) -> {agent: action}`` for every live agent."""

    name: str

    def reset(self, env: Any) -> None: ...

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]: ...


class RoutePolicy:
    """Base of the simple policies: one route per collaborator from :meth:`route` (``fixed_route``
    for every agent unless overridden), a fixed ego action."""

    name = "route"
    fixed_route: Route | None = None

    def __init__(self, alignment: Alignment = Alignment.NONE, smoothing: bool = False) -> None:
        self.alignment = Alignment(alignment)
        self.smoothing = bool(smoothing)
        self._last: dict[str, Any] = {}

    def reset(self, env: Any) -> None:  # noqa: ARG002 - stateless by default
        self._last = {}

    def route(self, agent: str, observation: Mapping[str, Any]) -> Route:
        if self.fixed_route is None:
            raise NotImplementedError(f"{type(self).__name__} sets neither fixed_route nor route()")
        return self.fixed_route

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:  # noqa: ARG002
        actions: dict[str, Any] = {EGO: np.array([int(self.alignment), int(self.smoothing)], dtype=np.int64)}
        for agent, obs in observations.items():
            if agent != EGO:
                actions[agent] = int(self.route(agent, obs))
        self._last = {a: Route(v).name for a, v in actions.items() if a != EGO}
        return actions

    def explain(self) -> dict[str, Any]:
        """Routes of the last step."""
        return {"routes": dict(self._last)}
