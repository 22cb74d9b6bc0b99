"""The encoder contract every backbone family implements: point clouds in, BEV feature map out."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn

from hydra_env.perception.grid import BEVGrid

__all__ = ["BEVEncoder"]


class BEVEncoder(nn.Module, ABC):
    """Voxelisation + feature net + BEV backbone of one architecture.

    ``forward(points)`` takes a batch as a list of ``(N_i, 4)`` float32 tensors (x, y, z,
    intensity in the agent's base frame, see :mod:`hydra_env.perception.grid`; points outside
    the range are ignored by the encoder itself) and returns the BEV feature map ``F`` of shape
    ``(B, out_channels, out_grid.ny, out_grid.nx)``: the message an agent sends.
    """

    arch: str
    voxel_size: tuple[float, float, float]
    out_channels: int
    out_grid: BEVGrid

    @abstractmethod
    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:  # pragma: no cover - interface
        ...
