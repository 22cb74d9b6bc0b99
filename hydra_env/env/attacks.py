"""Lying collaborators: an attacker's stay (:class:`ActiveAttack`) and the message it sends.

An :class:`~hydra_env.config.Attack` on an ``AgentSpec`` makes the agents of that kind attackers.
At its join an attacker draws what its attack needs for the whole stay (the spoofer's ghost
distance) through the env's generator, so episodes are deterministic under the seed, and episodes
with no attacker draw nothing more (bit for bit today's). What it sends:

* ``spoof`` / ``remove`` / ``perturb`` change the message: :func:`attacked_message` edits its boxes
  (:mod:`hydra_env.collab.attacks`) and, by PGD on the ego's collaborative head, its map
  (:mod:`hydra_env.perception.adversarial`). The message cache computes it once per frame and agent
  and keys it by the :class:`ActiveAttack`, so the attacked map is what the ego fuses, decodes
  locally, observes and sizes on the link, through every route and codec.
* ``pose`` changes the report only (:func:`pose_lie`, added to the noisy reported pose);
* ``replay`` changes which frame's message arrives (:func:`replayed_index`), with the pose of then.

The attacker knows the ego's model and true poses (the white-box setting of the papers modelled);
it does not see the other collaborators' messages.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from hydra_env.collab.attacks import ghost_box, with_ghost, without_near
from hydra_env.config import Attack
from hydra_env.core.classes import CLASS_NAMES
from hydra_env.core.detections import Detections
from hydra_env.env.types import Message
from hydra_env.geometry.transforms import se2_inverse
from hydra_env.perception.adversarial import fused_loss, head_targets, local_loss, pgd
from hydra_env.perception.collaborative import CollaborativeModel

__all__ = ["ActiveAttack", "MESSAGE_ATTACKS", "attacked_message", "draw_attack", "pose_lie", "replayed_index"]

MESSAGE_ATTACKS = ("spoof", "remove", "perturb")
"""The attacks that change the message itself (the others change its pose or its frame)."""

_VEHICLE = CLASS_NAMES.index("vehicle")
_DEFAULT_Z = 0.8
"""Ghost centre height (base frame, metres) when the sender has no vehicle box to copy it from."""


@dataclass(frozen=True)
class ActiveAttack:
    """One attacker's attack for one stay: its config and what it drew when it joined (hashable: the
    message cache keys the attacked products by it)."""

    attack: Attack
    ego_domain: str  # the ego's scan domain (the PGD of ``perturb`` fuses with the ego's map)
    ghost_distance: float = 0.0  # spoof: metres ahead of the ego

    @property
    def kind(self) -> str:
        return self.attack.kind

    @property
    def changes_message(self) -> bool:
        """Whether the message (boxes or map) differs from the honest one."""
        return self.attack.kind in MESSAGE_ATTACKS


def draw_attack(attack: Attack, ego_domain: str, rng: np.random.Generator) -> ActiveAttack:
    """The stay's attack: a spoofer draws its ghost distance uniformly in ``ghost_distance``."""
    if attack.kind == "spoof":
        low, high = attack.ghost_distance
        return ActiveAttack(attack, ego_domain, float(rng.uniform(low, high)))
    return ActiveAttack(attack, ego_domain)


def pose_lie(active: ActiveAttack | None) -> np.ndarray | None:
    """``(3,)`` world-frame offset (x m, y m, yaw rad) a pose liar adds to its report; None otherwise."""
    if active is None or active.kind != "pose":
        return None
    dx, dy, dyaw = active.attack.pose_offset
    return np.array([dx, dy, np.deg2rad(dyaw)], dtype=np.float64)


def replayed_index(active: ActiveAttack | None, index: int, joined_index: int) -> int:
    """Frame (in the sequence) whose message a collaborator sends at frame ``index``: a replayer's
    ``lag`` frames before, at most back to the frame it joined at; everyone else's ``index``."""
    if active is None or active.kind != "replay":
        return index
    return max(joined_index, index - active.attack.lag)


def attacked_message(honest: Message, active: ActiveAttack, ego_in_sender: np.ndarray,
                     model: CollaborativeModel, to_ego: Callable[[torch.Tensor], torch.Tensor],
                     ego_map: torch.Tensor | None, score_threshold: float) -> Message:
    """The message an attacker sends instead of ``honest`` (its own map and boxes, its frame).

    ``ego_in_sender``: the ego's true pose in the sender's frame; ``to_ego``: the sent map onto the
    ego's grid, differentiably (adapt or the sender's aligner); ``ego_map``: the ego's own map
    (``perturb`` only)."""
    a = active.attack
    grid = model.info.feature_grid
    device = honest.features.device
    dets, features = honest.detections, honest.features
    if a.kind == "spoof":
        vehicles = dets.boxes[dets.labels == _VEHICLE]
        z = float(np.median(vehicles[:, 2])) if len(vehicles) else _DEFAULT_Z
        dets = with_ghost(dets, ghost_box(ego_in_sender, active.ghost_distance, z))
    elif a.kind == "remove":
        dets, _ = without_near(dets, ego_in_sender[:2], a.remove_radius)
    if not a.attacks_map:
        return Message(features, dets, honest.info)
    if ego_map is None:
        raise ValueError(f"attacked_message: {a.kind!r} on the map fuses with the ego's map; got ego_map=None")
    sender_in_ego = se2_inverse(np.asarray(ego_in_sender, dtype=np.float64))
    clean = model.fuse(ego_map, [to_ego(features)], sender_in_ego[None], score_threshold)  # ego frame
    ego_map = ego_map.to(device)
    if a.kind == "perturb":  # ROBOSAC: away from the clean fused detections
        loss = fused_loss(model, ego_map, to_ego, sender_in_ego, head_targets(clean, grid, device))
        return Message(pgd(features, loss, a.eps, a.iterations, a.step_size, ascend=True).contiguous(), dets, honest.info)
    # Targeted: the ego's decoding of the map alone shows the lie, and so does its fusion with the ego's map.
    wanted = _lie_in_ego_frame(clean, a, active)
    alone = local_loss(model, to_ego, head_targets(dets, grid, device))
    fused = fused_loss(model, ego_map, to_ego, sender_in_ego, head_targets(wanted, grid, device))
    features = pgd(features, lambda x: alone(x) + fused(x), a.eps, a.iterations, a.step_size, ascend=False)
    return Message(features.contiguous(), dets, honest.info)


def _lie_in_ego_frame(clean: Detections, attack: Attack, active: ActiveAttack) -> Detections:
    """What the attacker wants the ego's fused output to be (ego frame): the clean fused boxes with the
    ghost added (spoof) or without the boxes within ``remove_radius`` of the ego (remove)."""
    if attack.kind == "remove":
        return without_near(clean, np.zeros(2), attack.remove_radius)[0]
    vehicles = clean.boxes[clean.labels == _VEHICLE]
    z = float(np.median(vehicles[:, 2])) if len(vehicles) else _DEFAULT_Z
    return with_ghost(clean, ghost_box(np.zeros(3), active.ghost_distance, z))

