"""Agent churn: who joins (bound to a free world entity in comm range), with which kind, and when
they leave (lifetime over, or out of range). Every draw goes through the env's generator."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from hydra_env.config import AgentSpec, ChurnConfig
from hydra_env.data.frame import Frame
from hydra_env.env.attacks import draw_attack
from hydra_env.env.noise import PoseNoiseProcess
from hydra_env.env.types import EGO_INDEX, Collaborator
from hydra_env.perception.types import ModelInfo

__all__ = ["Churn", "kind_of"]


def kind_of(info: ModelInfo, domain: str, ego: ModelInfo) -> str:
    """The paper's kind of a collaborator running ``info`` on ``domain`` scans, seen by ``ego``."""
    if info.arch == "second":
        return "X_S"
    if info.arch == "voxelnet":
        return "X_V"
    return "H_P" if info.name == ego.name and domain == ego.domain else "X_P"


class Churn:
    """The live collaborators of an episode and the process that changes them.

    ``pool`` holds the fresh ids (used in order, never twice per episode); ``model_info(name)``
    gives a zoo model's metadata. A collaborator is bound to a world id (``Collaborator.world_id``);
    masks over agents follow the frame's agent arrays (agent index 0 is the ego).
    """

    def __init__(self, config: ChurnConfig, comm_range: float, pool: list[str], ego: ModelInfo,
                 model_info: Callable[[str], ModelInfo]) -> None:
        self.config = config
        self.comm_range = comm_range
        self.pool = pool
        self.ego = ego
        self.model_info = model_info
        self.live: dict[str, Collaborator] = {}
        self.next_id = 0
        self.failed_joins = 0

    def reset(self) -> None:
        """Forget every collaborator and rewind the id pool (a new episode)."""
        self.live = {}
        self.next_id = 0
        self.failed_joins = 0

    # -- queries ----------------------------------------------------------------------------
    def in_range(self, frame: Frame) -> np.ndarray:
        """Mask over the frame's agents within comm range of the ego (the ego excluded)."""
        d = np.hypot(*(frame.agent_poses[:, :2] - frame.agent_poses[EGO_INDEX, :2]).T)
        mask = d <= self.comm_range
        mask[EGO_INDEX] = False
        return mask

    # -- changes ----------------------------------------------------------------------------
    def join(self, spec: AgentSpec, frame: Frame, step: int, rng: np.random.Generator) -> Collaborator | None:
        """Bind a new agent of kind ``spec`` to a random free world entity in range; None if none is
        free or the id pool is spent."""
        bound = {c.world_id for c in self.live.values()}
        free = [int(i) for i in np.flatnonzero(self.in_range(frame)) if int(frame.agent_ids[i]) not in bound]
        if not free or self.next_id >= len(self.pool):
            self.failed_joins += 1
            return None
        agent_index = free[int(rng.integers(len(free)))]
        info = self.model_info(spec.model)
        domain = spec.domain or info.domain
        lifetime = self.config.mean_lifetime
        leaves = None if lifetime is None else step + max(1, int(round(rng.exponential(lifetime))))
        noise = PoseNoiseProcess(self.config.noise_of(spec), rng.spawn(1)[0])
        attack = None if spec.attack is None else draw_attack(spec.attack, self.ego.domain, rng)  # honest: no draw
        c = Collaborator(agent_id=self.pool[self.next_id], world_id=int(frame.agent_ids[agent_index]), model=spec.model,
                         domain=domain, kind=kind_of(info, domain, self.ego), arch=info.arch, joined_step=step,
                         leaves_step=leaves, noise_state=noise, link=spec.link, attack=attack)
        self.next_id += 1
        self.live[c.agent_id] = c
        return c

    def join_initial(self, frame: Frame, rng: np.random.Generator) -> list[Collaborator]:
        """Join the agents present at reset (``config.initial``, in order); those that joined."""
        specs = self.config.initial
        if self.config.shuffle_initial:  # drawn only when asked: other configs' streams stay as they were
            specs = tuple(specs[int(i)] for i in rng.permutation(len(specs)))
        joined = [self.join(spec, frame, 0, rng) for spec in specs]
        return [c for c in joined if c is not None]

    def departures(self, frame: Frame, step: int) -> list[str]:
        """Agents whose stay ends before ``frame`` (lifetime over after ``step``, or out of range)."""
        gone = []
        in_range = self.in_range(frame)
        for a, c in self.live.items():
            expired = c.leaves_step is not None and step >= c.leaves_step
            away = self.config.leave_out_of_range and not in_range[frame.agent_index(c.world_id)]
            if expired or away:
                gone.append(a)
        for a in gone:
            del self.live[a]
        return gone

    def arrivals(self, frame: Frame, step: int, rng: np.random.Generator) -> list[Collaborator]:
        """Poisson(``arrival_rate``) new agents of kinds drawn from ``mix`` by weight."""
        if self.config.arrival_rate <= 0:
            return []
        n = int(rng.poisson(self.config.arrival_rate))
        weights = np.array([s.weight for s in self.config.mix], dtype=np.float64)
        out = []
        for _ in range(n):
            spec = self.config.mix[int(rng.choice(len(weights), p=weights / weights.sum()))]
            c = self.join(spec, frame, step, rng)
            if c is not None:
                out.append(c)
        return out
