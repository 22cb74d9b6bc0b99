"""Detector and fusion-operator plug-ins of the env-integration tests (issue 33), imported only when a
test allows this module (``allow_modules=("hydra_test_plugins",)``)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from hydra_env.perception import zoo
from hydra_env.perception.warp import warp_to_ego

THIN_CHANNELS = 32


class Thin:
    """A detector sending 32 of ``pp-d0-s7``'s 64 channels (another channel count than the ego's), its
    own boxes decoded from them with the missing channels at zero."""

    def __init__(self, device: str = "cpu") -> None:
        self.inner = zoo.load("pp-d0-s7").to(device)
        self.info = replace(self.inner.info, name="thin", feature_channels=THIN_CHANNELS)

    def encode(self, points: np.ndarray) -> torch.Tensor:
        return self.inner.encode(points)[:THIN_CHANNELS].contiguous()

    def decode(self, features: torch.Tensor, score_threshold: float = 0.1):  # noqa: ANN201
        full = torch.cat([features, features.new_zeros((64 - THIN_CHANNELS, *features.shape[1:]))])
        return self.inner.decode(full, score_threshold)


class Coarse(Thin):
    """A detector whose maps are not on the grid its card declares (refused when it loads)."""

    def encode(self, points: np.ndarray) -> torch.Tensor:
        return super().encode(points)[:, ::2, ::2].contiguous()


class MaxFusion:
    """Stage 1 as the element-wise max of the ego's map and the members' warped maps, decoded by the
    ego's own collaborative head alone: a fusion operator unlike the shipped pyramid fusion."""

    def __init__(self, device: str = "cpu") -> None:
        self.ego = zoo.load_collaborative("pp-d0-s0").to(device)
        self.info = self.ego.info
        self.calls = 0

    def fuse(self, ego_features: torch.Tensor, collaborator_features, rel_poses, score_threshold: float = 0.1):  # noqa: ANN001, ANN201
        self.calls += 1
        fused = ego_features.clone()
        poses = np.asarray(rel_poses, dtype=np.float64).reshape(-1, 3)
        for f, p in zip(collaborator_features, poses):
            fused = torch.maximum(fused, warp_to_ego(f[None], self.info.feature_grid, p[None])[0])
        return self.ego.decode_alone(fused, score_threshold)


class NarrowFusion(MaxFusion):
    """A fusion operator that fuses 32-channel maps: not the ego's (refused when it loads)."""

    def __init__(self, device: str = "cpu") -> None:
        super().__init__(device)
        self.info = replace(self.info, name="narrow", feature_channels=32)


IMPORTED = True
