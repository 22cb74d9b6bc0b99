"""Projected gradient descent on a sent feature map against the ego's collaborative head.

A lying collaborator that knows the ego's model (the white-box setting of ROBOSAC, ICCV 2023, and
of Zhang et al., USENIX Security 2024) perturbs the map it sends inside an L-inf ball: *targeted*,
towards the head targets of the boxes it wants the ego to see (a ghost added, real objects taken
out), or *untargeted*, away from the clean detections (ROBOSAC's attack on the fused output). The
loss is the head's own training loss (:func:`hydra_env.perception.head.head_loss`) on the ego's
collaborative path, so "the ego's decoding shows the ghost" is what the descent optimises.

Deterministic: no random start, signed gradients (L-inf PGD, Madry et al.), a fixed step count.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from hydra_env.core.detections import Detections
from hydra_env.perception.collaborative import CollaborativeModel
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.head import build_targets, collate_targets, head_loss

__all__ = ["fused_loss", "head_targets", "local_loss", "pgd"]

Loss = Callable[[torch.Tensor], torch.Tensor]
"""A scalar loss of a sent map ``(C, H, W)``."""


def head_targets(dets: Detections, grid: BEVGrid, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """The head's training targets (batch of one) for the boxes ``dets`` on ``grid``."""
    t = collate_targets([build_targets(dets.boxes, dets.labels, grid)])
    return {k: v.to(device) for k, v in t.items()}


def local_loss(model: CollaborativeModel, to_ego: Callable[[torch.Tensor], torch.Tensor],
               targets: dict[str, torch.Tensor]) -> Loss:
    """Head loss of the ego's decoding of one sent map alone (the local decoding, the sender's frame):
    ``to_ego`` maps the sent map onto the ego's grid (adapt or aligner, differentiable)."""
    def loss(x: torch.Tensor) -> torch.Tensor:
        out, _ = model.fused_outputs([to_ego(x)[None]], [np.zeros((0, 3))])
        return head_loss(out, targets)["total"]

    return loss


def fused_loss(model: CollaborativeModel, ego_map: torch.Tensor, to_ego: Callable[[torch.Tensor], torch.Tensor],
               pose: np.ndarray, targets: dict[str, torch.Tensor]) -> Loss:
    """Head loss of the fused output of the ego's map and one sent map placed at ``pose (3,)`` (the
    sender in the ego frame); ``targets`` in the ego frame."""
    poses = np.asarray(pose, dtype=np.float64).reshape(1, 3)

    def loss(x: torch.Tensor) -> torch.Tensor:
        out, _ = model.fused_outputs([torch.stack([ego_map, to_ego(x)])], [poses])
        return head_loss(out, targets)["total"]

    return loss


def pgd(x: torch.Tensor, loss: Loss, eps: float, steps: int, step_size: float, ascend: bool) -> torch.Tensor:
    """``x + delta`` with ``|delta| <= eps`` after ``steps`` signed-gradient steps of ``step_size``:
    up the loss (``ascend``, untargeted) or down it (targeted). The model's weights get no gradient."""
    x = x.detach()
    delta = torch.zeros_like(x, requires_grad=True)
    sign = 1.0 if ascend else -1.0
    with torch.enable_grad():
        for _ in range(steps):
            (grad,) = torch.autograd.grad(loss(x + delta), delta)
            with torch.no_grad():
                delta += sign * step_size * grad.sign()
                delta.clamp_(-eps, eps)
    return (x + delta).detach()
