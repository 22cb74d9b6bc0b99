"""Plain data exchanged by perception code: detections and model metadata."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from hydra_env.perception.grid import BEVGrid

__all__ = ["ALIGNER_OPTIONS", "ARCHITECTURES", "Detections", "ModelInfo"]

ARCHITECTURES: tuple[str, ...] = ("pointpillars", "second", "voxelnet")
"""Backbone families (the paper's P, S, V)."""

ALIGNER_OPTIONS: dict[str, int] = {"hidden": 64, "blocks": 1}
"""Default width and depth of a feature aligner (:mod:`hydra_env.perception.aligner`; 13 k parameters
for a 128-channel sender; a second block cost 25 % more per training step on 2 threads)."""


@dataclass(frozen=True, eq=False)
class Detections:
    """Boxes ``(K, 7)`` float64 in the detecting agent's base frame, scores ``(K,)``, labels ``(K,)``."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray

    def __post_init__(self) -> None:
        k = len(self.boxes)
        if self.boxes.shape != (k, 7) or self.scores.shape != (k,) or self.labels.shape != (k,):
            raise ValueError(
                f"Detections need boxes (K, 7), scores (K,), labels (K,); got {self.boxes.shape}, "
                f"{self.scores.shape}, {self.labels.shape}"
            )

    def __len__(self) -> int:
        return int(len(self.boxes))

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def select(self, keep: np.ndarray) -> Detections:
        """The detections at indices / mask ``keep``."""
        return Detections(self.boxes[keep], self.scores[keep], self.labels[keep])


@dataclass(frozen=True)
class ModelInfo:
    """What a model is: the metadata an agent may announce (architecture, grid) and its provenance."""

    name: str
    arch: str
    domain: str
    seed: int
    feature_channels: int
    feature_grid: BEVGrid  # grid of the BEV feature map F it sends
    voxel_size: tuple[float, float, float]  # its input voxelisation (x, y, z) in metres

    def __post_init__(self) -> None:
        if self.arch not in ARCHITECTURES:
            raise ValueError(f"ModelInfo.arch must be one of {ARCHITECTURES}; got {self.arch!r}")

    def to_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["voxel_size"] = list(self.voxel_size)
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ModelInfo:
        d = dict(data)
        d["feature_grid"] = BEVGrid(**d["feature_grid"])
        d["voxel_size"] = tuple(d["voxel_size"])
        return cls(**d)
