"""Plain data of the environment: routes, alignment choices, agents and their messages."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import torch

from hydra_env.core.detections import Detections

from hydra_env.perception.types import ModelInfo

__all__ = ["EGO", "EGO_INDEX", "Alignment", "Collaborator", "Message", "Route"]

EGO = "ego"
"""The ego's agent id (the one definition; ``hydra_env.EGO`` re-exports it)."""

EGO_INDEX = 0
"""The ego's agent index: its row in every frame's agent arrays (``Frame.agent_ids``, ``agent_poses``)."""


class Route(IntEnum):
    """What the ego does with a collaborator's message this frame (its action)."""

    DROP = 0
    LATE = 1
    INTERMEDIATE = 2


class Alignment(IntEnum):
    """The ego's pose alignment before fusing (first entry of its action)."""

    NONE = 0
    COALIGN = 1
    AG_PGO = 2


@dataclass(frozen=True, eq=False)
class Message:
    """What an agent sends each frame: its feature map, its own boxes (its base frame), its model."""

    features: torch.Tensor  # (C, H, W) in the sender's grid
    detections: Detections
    info: ModelInfo


@dataclass(eq=False)
class Collaborator:
    """A live collaborator: its id, the world entity it is bound to, its kind and its stay."""

    agent_id: str
    world_id: int  # id of the world entity it is bound to (a CAV's object id or an RSU id)
    model: str  # zoo name of its detector
    domain: str  # sensor domain of its scans
    kind: str  # E_P, H_P, X_P, X_S or X_V (privileged)
    arch: str  # architecture it announces (metadata)
    joined_step: int
    leaves_step: int | None  # the step at whose end its lifetime is over (None: stays)
    noise_state: "object"  # a PoseNoiseProcess
    link: "object | None" = None  # its kind's own LinkConfig (AgentSpec.link), or None: EnvConfig.link
    attack: "object | None" = None  # its stay's ActiveAttack (AgentSpec.attack; env/attacks.py), or None: honest

