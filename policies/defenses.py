"""Defenses against lying collaborators (issue 31) as fusion policies: who is DROPped, and why.

Each defense routes like HyDRA (Soft-AP routing, AG-PGO) and DROPs the collaborators it suspects.
Its ``explain()`` gives ``suspicion`` per agent (higher: more suspect), from which the bench draws
each defense's ROC; a DROP is the decision at its threshold.

* :class:`SoftAPGuard`: HyDRA's own classifier read as a guard. An agent whose map the ego can read
  (``S_domain >= readable``: not another domain's, whose maps decode to almost nothing) but whose
  boxes disagree with that reading (``S_domain < tau``) is DROPped instead of sent LATE.
  ``suspicion``: ``1 - S_domain`` of a readable map, 0 of another domain's (no evidence either way).
* :class:`Consensus`: ROBOSAC's consensus (Li et al., ICCV 2023): the ego fuses itself with one
  collaborator at a time (its HyDRA route; the env's own fusion, played from a snapshot and
  restored) and compares the result with its own detections by the Jaccard index of the two box
  sets (boxes matched one to one at BEV IoU >= ``match_iou``); below ``threshold`` (ROBOSAC's 0.3)
  the collaborator is not in consensus and is DROPped. With one attacker among few collaborators
  testing each alone is ROBOSAC's sampling done exhaustively. ``suspicion``: ``1 - Jaccard``.
* :class:`OccupancyGuard`: CAD's occupancy consistency (Zhang et al., USENIX Security 2024) on the
  ego's own LiDAR (``EnvConfig.observe_ray_evidence``): over a collaborator's confident boxes
  (score >= ``min_score``) placed at its reported pose that none of the ego's points hit, the most
  ray samples per 0.5 m footprint cell that crossed them at body height (``free_space_score``); at
  ``threshold`` or more (150: an honest agent's boxes reached 15-83 on held-out world 9101, a
  ghost 224-343) the collaborator is DROPped. ``suspicion``: that score.
* :class:`PoseGuard`: the pose a collaborator reports against what its boxes say. The paper's AG-PGO
  (no prior: the claimed accuracy is not trusted) aligns its boxes at its reported pose to the
  ego's own; a correction beyond ``max_shift`` metres or ``max_turn`` degrees, far outside honest
  localisation error, DROPs it (a pose liar; a replayer, whose old boxes no longer fit).
  ``suspicion``: the larger of the shift / ``max_shift`` and the turn / ``max_turn`` (0 without
  enough matches to align).
* :class:`AttackOracle` (``oracle_guard``): privileged, the bound of every DROP-based defense: HyDRA
  with exactly the true attackers DROPped; ``oracle_fuse`` the same with their maps fused instead.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from hydra_env import EGO, Alignment, Route, unpack_boxes
from hydra_env.core.ranges import in_range
from hydra_env.env.snapshot import restore, snapshot
from hydra_env.env.suspicion import POSE_CHECK, free_space_score, pose_correction
from hydra_env.geometry.iou import bev_iou
from policies.base import check_number
from policies.hydra import HyDRA

__all__ = ["POSE_CHECK", "AttackOracle", "Consensus", "OccupancyGuard", "PoseGuard", "SoftAPGuard", "box_set_jaccard", "free_space_score",
           "pose_correction"]


def box_set_jaccard(a: np.ndarray, b: np.ndarray, match_iou: float = 0.5) -> float:
    """Jaccard index of two box sets ``(N, 7)``, ``(M, 7)``: one-to-one matches at BEV IoU >=
    ``match_iou`` (Hungarian on IoU) over ``N + M - matches``; 1.0 for two empty sets."""
    if len(a) == 0 and len(b) == 0:
        return 1.0
    if len(a) == 0 or len(b) == 0:
        return 0.0
    iou = bev_iou(np.asarray(a, dtype=np.float64)[:, :7], np.asarray(b, dtype=np.float64)[:, :7])
    rows, cols = linear_sum_assignment(-iou)
    matches = int((iou[rows, cols] >= match_iou).sum())
    return matches / (len(a) + len(b) - matches)


class SoftAPGuard(HyDRA):
    """HyDRA, DROPping a collaborator whose readable map disagrees with its boxes (module docstring)."""

    name = "softap_guard"

    def __init__(self, tau: float = 0.2, readable: float = 0.02, sigma: float = 0.1,
                 alignment: Alignment = Alignment.AG_PGO) -> None:
        super().__init__(tau=tau, sigma=sigma, alignment=alignment)
        self.readable = check_number("SoftAPGuard", "readable", readable, 0.0, 1.0)

    def route(self, agent: str, observation: Mapping[str, Any]) -> Route:
        route = super().route(agent, observation)
        s = self._frame_scores[agent]
        return Route.DROP if self.readable <= s < self.tau else route

    def explain(self) -> dict[str, Any]:
        """HyDRA's explanation and ``suspicion``: ``1 - S_domain`` of a readable map, 0 of an unreadable one."""
        return {**super().explain(),
                "suspicion": {a: 1.0 - s if s >= self.readable else 0.0 for a, s in self._frame_scores.items()}}


class Consensus:
    """ROBOSAC-style consensus of each collaborator's fusion with the ego's own view (module docstring)."""

    name = "consensus"

    def __init__(self, threshold: float = 0.3, match_iou: float = 0.5, tau: float = 0.2,
                 alignment: Alignment = Alignment.AG_PGO) -> None:
        self.threshold = check_number("Consensus", "threshold", threshold, 0.0, 1.0)
        self.match_iou = check_number("Consensus", "match_iou", match_iou, 0.0, 1.0, low_open=True)
        self.hydra = HyDRA(tau=tau, alignment=alignment)
        self.alignment = self.hydra.alignment
        self._env: Any = None
        self._jaccard: dict[str, float] = {}
        self._last: dict[str, str] = {}

    def reset(self, env: Any) -> None:
        """Keep the env (unwrapped: the test fusions step it from a snapshot) and start HyDRA."""
        self._env = env.unwrapped
        self.hydra.reset(env)
        self._jaccard, self._last = {}, {}

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:
        if self._env is None:
            raise RuntimeError("Consensus.act before reset(env): it fuses through the env")
        planned = self.hydra.act(observations, infos)
        agents = [a for a in observations if a != EGO]
        ego_boxes, _ = unpack_boxes("detections", observations[EGO])
        ego_boxes = ego_boxes[in_range(ego_boxes, self._env.config.eval_range)]
        snap = snapshot(self._env)
        self._jaccard = {}
        try:
            for a in agents:
                if planned[a] == Route.DROP:
                    continue
                restore(self._env, snap)
                trial = {EGO: np.array([int(self.alignment), 0], dtype=np.int64),
                         **{b: int(planned[a]) if b == a else int(Route.DROP) for b in agents}}
                self._env.step(trial)
                self._jaccard[a] = box_set_jaccard(self._env.last.final.boxes, ego_boxes, self.match_iou)
        finally:
            restore(self._env, snap)
        actions = dict(planned)
        for a, j in self._jaccard.items():
            if j < self.threshold:
                actions[a] = int(Route.DROP)
        self._last = {a: Route(int(actions[a])).name for a in agents}
        return actions

    def explain(self) -> dict[str, Any]:
        """Routes, each tested agent's Jaccard with the ego's view and its ``suspicion`` (1 - Jaccard)."""
        return {"routes": dict(self._last), "jaccard": dict(self._jaccard),
                "suspicion": {a: 1.0 - j for a, j in self._jaccard.items()}}



class _ScoringGuard(HyDRA):
    """HyDRA plus a per-collaborator suspicion scored against the ego's observation: a collaborator
    whose :meth:`_score` passes :meth:`_drops` is DROPped; ``explain()["suspicion"]`` holds the scores."""

    def __init__(self, tau: float, alignment: Alignment) -> None:
        super().__init__(tau=tau, alignment=alignment)
        self._ego: Mapping[str, Any] = {}
        self._scores: dict[str, float] = {}

    def _score(self, observation: Mapping[str, Any]) -> float:
        raise NotImplementedError

    def _drops(self, score: float) -> bool:
        raise NotImplementedError

    def act(self, observations: Mapping[str, Any], infos: Mapping[str, Any]) -> dict[str, Any]:
        self._ego = observations[EGO]
        self._scores = {}
        return super().act(observations, infos)

    def route(self, agent: str, observation: Mapping[str, Any]) -> Route:
        route = super().route(agent, observation)
        self._scores[agent] = score = self._score(observation)
        return Route.DROP if self._drops(score) else route

    def explain(self) -> dict[str, Any]:
        return {**super().explain(), "suspicion": dict(self._scores)}


class OccupancyGuard(_ScoringGuard):
    """HyDRA, DROPping a collaborator whose boxes stand where the ego's rays found free space."""

    name = "occupancy_guard"

    def __init__(self, threshold: float = 150.0, min_score: float = 0.3, tau: float = 0.2,
                 alignment: Alignment = Alignment.AG_PGO) -> None:
        super().__init__(tau, alignment)
        self.threshold = check_number("OccupancyGuard", "threshold", threshold, 0.0, 1e9, low_open=True)
        self.min_score = check_number("OccupancyGuard", "min_score", min_score, 0.0, 1.0)

    def _score(self, observation: Mapping[str, Any]) -> float:
        return free_space_score(observation, self._ego, self.min_score)

    def _drops(self, score: float) -> bool:
        return score >= self.threshold


class PoseGuard(_ScoringGuard):
    """HyDRA, DROPping a collaborator whose boxes say its reported pose is off (module docstring)."""

    name = "pose_guard"

    def __init__(self, max_shift: float = 1.5, max_turn: float = 3.0, tau: float = 0.2,
                 alignment: Alignment = Alignment.AG_PGO) -> None:
        super().__init__(tau, alignment)
        self.max_shift = check_number("PoseGuard", "max_shift", max_shift, 0.0, 1e6, low_open=True)
        self.max_turn = check_number("PoseGuard", "max_turn", max_turn, 0.0, 180.0, low_open=True)

    def _score(self, observation: Mapping[str, Any]) -> float:
        c = pose_correction(observation, self._ego)
        return 0.0 if c is None else max(c[0] / self.max_shift, c[1] / self.max_turn)

    def _drops(self, score: float) -> bool:
        return score > 1.0


class AttackOracle(HyDRA):
    """Privileged, a bound and not a defense: HyDRA's routes with every true attacker given ``route``
    (read from the env's churn state, which no observation carries).

    ``route="drop"`` (``oracle_guard``): what a perfect DROP-based detector gets back. Where it stays
    below the attack-free AP, the loss was the liar's honest contribution (an H_P's intermediate
    gain), which no defense that refuses the liar's message can recover. ``route="late"``: its boxes
    fused, whatever it sends; ``"intermediate"`` (``oracle_fuse``): its map. With the ``"drop"``
    bound, the best any routing of the liar can do (``docs/attacks.md``)."""

    name = "oracle_guard"

    ROUTES: Mapping[str, Route] = MappingProxyType({"drop": Route.DROP, "late": Route.LATE,
                                                    "intermediate": Route.INTERMEDIATE})
    """The routes ``route`` names."""

    def __init__(self, route: str = "drop", **hydra: Any) -> None:
        if not isinstance(route, str) or route not in self.ROUTES:
            raise ValueError(f"AttackOracle: route must be one of {sorted(self.ROUTES)}; got {route!r}")
        super().__init__(**hydra)
        self._liar_route = self.ROUTES[route]

    def reset(self, env: Any) -> None:
        super().reset(env)
        self._env = env.unwrapped

    def route(self, agent: str, observation: Mapping[str, Any]) -> Route:
        route = super().route(agent, observation)
        stay = self._env.churn.live.get(agent)
        return self._liar_route if stay is not None and stay.attack is not None else route
