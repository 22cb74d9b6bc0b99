"""`Detector`: one agent's single-agent model — an encoder of some architecture plus the shared head.

``encode(points) -> F`` is the message an agent sends; ``decode(F) -> Detections`` is its own head
(the boxes it transmits). Both run in eval mode without gradients; ``forward`` is the training path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from hydra_env.perception.encoder import BEVEncoder
from hydra_env.perception.head import NUM_CLASSES, CenterHead, decode_head
from hydra_env.core.detections import Detections
from hydra_env.perception.types import ModelInfo

__all__ = ["Detector", "build_encoder", "to_point_tensors"]


def build_encoder(arch: str) -> BEVEncoder:
    """A fresh encoder of architecture ``arch`` (``pointpillars``, ``second`` or ``voxelnet``)."""
    if arch == "pointpillars":
        from hydra_env.perception.pointpillars import PointPillarsEncoder

        return PointPillarsEncoder()
    if arch == "second":
        from hydra_env.perception.second import SecondEncoder

        return SecondEncoder()
    if arch == "voxelnet":
        from hydra_env.perception.voxelnet import VoxelNetEncoder

        return VoxelNetEncoder()
    raise ValueError(f"unknown architecture {arch!r}; valid: pointpillars, second, voxelnet")


def to_point_tensors(points: np.ndarray | torch.Tensor | Sequence[np.ndarray | torch.Tensor]) -> list[torch.Tensor]:
    """One cloud ``(N, 4)`` or a sequence of clouds as a list of float32 tensors (validated)."""
    clouds = [points] if isinstance(points, (np.ndarray, torch.Tensor)) and np.ndim(points) == 2 else list(points)
    out = []
    for i, p in enumerate(clouds):
        t = torch.as_tensor(np.asarray(p, dtype=np.float32) if isinstance(p, np.ndarray) else p, dtype=torch.float32)
        if t.dim() != 2 or t.shape[1] != 4:
            raise ValueError(f"point cloud {i} must have shape (N, 4) as x, y, z, intensity; got {tuple(t.shape)}")
        out.append(t)
    return out


class Detector(nn.Module):
    """Encoder + CenterHead with its metadata (``info``)."""

    def __init__(self, info: ModelInfo, encoder: BEVEncoder | None = None) -> None:
        super().__init__()
        self.encoder = encoder if encoder is not None else build_encoder(info.arch)
        if self.encoder.arch != info.arch:
            raise ValueError(f"encoder architecture {self.encoder.arch!r} does not match info.arch {info.arch!r}")
        self.head = CenterHead(self.encoder.out_channels, self.encoder.out_grid)
        self.info = info

    @classmethod
    def create(cls, name: str, arch: str, domain: str, seed: int) -> Detector:
        """A freshly initialised detector (weights seeded by ``seed``)."""
        torch.manual_seed(seed)
        encoder = build_encoder(arch)
        info = ModelInfo(name=name, arch=arch, domain=domain, seed=seed, feature_channels=encoder.out_channels,
                         feature_grid=encoder.out_grid, voxel_size=tuple(encoder.voxel_size))
        return cls(info, encoder)

    def forward(self, points: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Training path: feature maps ``(B, C, H, W)`` and head outputs ``(B, 12, H, W)``."""
        features = self.encoder(points)
        return features, self.head(features)

    @torch.no_grad()
    def encode(self, points: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The BEV feature map ``F`` ``(C, H, W)`` of one base-frame cloud ``(N, 4)``."""
        self.eval()
        device = self.device
        clouds = to_point_tensors(points)
        return self.encoder(clouds if device.type == "cpu" else [c.to(device) for c in clouds])[0]

    @property
    def device(self) -> torch.device:
        """Where this model's weights are (``.to(device)`` moves them)."""
        return next(self.head.parameters()).device

    @torch.no_grad()
    def decode(self, features: torch.Tensor, score_threshold: float = 0.1) -> Detections:
        """This model's own boxes from its feature map ``(C, H, W)`` (what the agent transmits)."""
        self.eval()
        expected = (self.info.feature_channels, self.info.feature_grid.ny, self.info.feature_grid.nx)
        if tuple(features.shape) != expected:
            raise ValueError(f"{self.info.name}: feature map must have shape {expected}; got {tuple(features.shape)}")
        return decode_head(self.head(features[None].to(self.device))[0], self.info.feature_grid, score_threshold)

    @torch.no_grad()
    def confidence(self, features: torch.Tensor) -> np.ndarray:
        """``(H, W)`` float32: per cell, the head's highest class probability on this model's own map
        (Where2comm's confidence map, which its sparse codec thresholds)."""
        self.eval()
        heat = self.head(features[None].to(self.device))[0, :NUM_CLASSES]
        return torch.sigmoid(heat).amax(dim=0).cpu().numpy().astype(np.float32, copy=False)

    def detect(self, points: np.ndarray | torch.Tensor, score_threshold: float = 0.1) -> Detections:
        """``decode(encode(points))``."""
        return self.decode(self.encode(points), score_threshold)
