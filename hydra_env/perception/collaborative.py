"""The ego's collaborative model: its PointPillars detector + pyramid fusion + a fused head.

* ``fuse``: stage-1 intermediate fusion — collaborators' feature maps warped into the ego frame with
  their (reported or corrected) relative poses, fused with the ego's map, decoded by the fused head.
* ``local_decode``: the paper's "local decoding" B_pred — one received map alone, in the sender's
  own grid (no warping, so no pose), through ``adapt`` when its shape differs, then the same
  fusion net and fused head. This path differs from the sender's single-agent head, so even a
  homogeneous (H_P) collaborator's B_pred is close to, not identical with, its transmitted boxes.

Its training (joint fine-tuning, :mod:`hydra_env.training.train_collaborative`, and the
frozen-detector fusion training, :mod:`hydra_env.training.train_fusion`) lives apart,
so running the model imports no data generation, metrics or progress bars.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from hydra_env.perception.adapt import adapt_to
from hydra_env.perception.detector import Detector
from hydra_env.perception.fusion import PyramidFusion
from hydra_env.perception.head import CenterHead, decode_head
from hydra_env.perception.protocols import check_fuse_inputs
from hydra_env.core.detections import Detections
from hydra_env.perception.types import ModelInfo
from hydra_env.perception.warp import warp_mask, warp_to_ego

__all__ = ["CollaborativeModel"]


class CollaborativeModel(nn.Module):
    """Detector (shared with homogeneous collaborators) + PyramidFusion + fused CenterHead."""

    def __init__(self, detector: Detector, fusion_options: dict | None = None) -> None:
        super().__init__()
        if detector.info.arch != "pointpillars":
            raise ValueError(f"the ego's collaborative model is built on PointPillars; got {detector.info.arch!r}")
        self.detector = detector
        grid = detector.info.feature_grid
        self.fusion_options = dict(fusion_options or {})
        self.fusion = PyramidFusion(detector.info.feature_channels, grid, **self.fusion_options)
        self.fused_head = CenterHead(self.fusion.out_channels, grid)

    @property
    def info(self) -> ModelInfo:
        return self.detector.info

    @torch.no_grad()
    def warm_start(self, points: Sequence[np.ndarray]) -> None:
        """Make the collaborative path start as the detector: the fusion net the identity for a lone
        agent (its BN calibrated on the maps of ``points``, a few base-frame scans) and the fused
        head a copy of the single-agent head. Joint training then only has to learn to fuse."""
        was_training = self.training
        self.eval()
        features = torch.cat([self.detector.encode(p)[None] for p in points])
        self.warm_start_from_maps(features)
        self.train(was_training)

    @torch.no_grad()
    def warm_start_from_maps(self, features: torch.Tensor) -> None:
        """:meth:`warm_start` from encoder maps ``(N, C, H, W)`` already computed."""
        self.fusion.init_identity(features)
        self.fused_head.load_state_dict(self.detector.head.state_dict())

    def fused_outputs(self, features: list[torch.Tensor], rel_poses: list[np.ndarray]) -> tuple[torch.Tensor, list]:
        """Training path: per sample ``features (N, C, H, W)`` (ego first, each in its own frame) and
        ``rel_poses (N - 1, 3)`` of the collaborators in the ego frame -> fused head outputs and logits."""
        grid = self.info.feature_grid
        stacks, masks = [], []
        for f, poses in zip(features, rel_poses):
            if len(f) > 1:
                warped = warp_to_ego(f[1:], grid, poses)
                stacks.append(torch.cat([f[:1], warped]))
                masks.append(torch.cat([torch.ones(1, 1, grid.ny, grid.nx, device=f.device),
                                        warp_mask(grid, poses, device=f.device)]))
            else:
                stacks.append(f)
                masks.append(torch.ones(1, 1, grid.ny, grid.nx, device=f.device))
        out = self.fusion(stacks, masks)
        return self.fused_head(out.fused), out.logits

    @torch.no_grad()
    def fuse(self, ego_features: torch.Tensor, collaborator_features: Sequence[torch.Tensor],
             rel_poses: np.ndarray | Sequence[Sequence[float]], score_threshold: float = 0.1) -> Detections:
        """Stage 1: boxes in the ego frame from the ego's map and collaborators' maps (``(C, H, W)``
        each, already in the ego architecture's shape) placed with ``rel_poses (K, 3)``."""
        self.eval()
        poses = check_fuse_inputs("fuse", self.info, ego_features, collaborator_features, rel_poses)
        device = self.detector.device  # maps come from caches, stores and codecs on the CPU
        stack = torch.stack([m.to(device) for m in (ego_features, *collaborator_features)])
        outputs, _ = self.fused_outputs([stack], [poses])
        return decode_head(outputs[0], self.info.feature_grid, score_threshold)

    @torch.no_grad()
    def local_decode(self, features: torch.Tensor, source: ModelInfo, score_threshold: float = 0.1) -> Detections:
        """B_pred: the ego's collaborative path on one received map alone, in the sender's frame."""
        return self.decode_alone(adapt_to(features, source, self.info), score_threshold)

    @torch.no_grad()
    def decode_alone(self, mapped: torch.Tensor, score_threshold: float = 0.1) -> Detections:
        """The collaborative path on one map already in the ego's shape (adapted or aligned), alone."""
        self.eval()
        outputs, _ = self.fused_outputs([mapped[None].to(self.detector.device)], [np.zeros((0, 3))])
        return decode_head(outputs[0], self.info.feature_grid, score_threshold)
