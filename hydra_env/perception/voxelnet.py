"""VoxelNet encoder: stacked voxel feature encoding (VFE) layers, a sparse 3D middle conv, BEV RPN.

VoxelNet (Zhou & Tuzel, 2018) groups points into voxels and learns each voxel's feature with
stacked VFE layers: a point-wise linear + BN + ReLU, a voxel-wise max, the max concatenated back
onto every point, again, and a final voxel max. Convolutional middle layers then mix voxels in
3D and a 2D RPN produces the BEV map.

Here (CPU budget of ~22 ms per scan):

* voxels 0.4 x 0.4 x 3 m as in the paper (grid 2 x 240 x 240), all points kept (``scatter_reduce``
  max over every point of a voxel: no per-voxel cap, no Python loop over voxels);
* point features (8): offset to the voxel centre (x, y, z, in voxel units), offset to the voxel's
  point mean (metres), height above ground (normalised), intensity;
* VFE(8 -> 32) [linear 8 -> 16], VFE(32 -> 64) [linear 32 -> 32], FCN 64 -> 64, voxel max;
* middle: one sparse conv, kernel = stride = (2, 3, 3), 64 -> 64: collapses z and downsamples
  x/y by 3 (0.4 m -> 1.2 m, 80 x 80); each voxel feeds exactly one BEV cell;
* RPN: a stride-1 block (3x3, 64 -> 48), a stride-2 block (3x3/s2 64 -> 96, 3x3 96 -> 96 at
  40 x 40, 2x2/s2 transposed up 96 -> 24) and a stride-4 block (3x3/s2 96 -> 96, 3x3 at 20 x 20,
  4x4/s4 transposed up 96 -> 24), concatenated: ``F`` = 96 channels at 1.2 m (80 x 80).

Resolution and channels differ from PointPillars (64 @ 0.8 m) and SECOND (128 @ 0.8 m) on
purpose: architecture heterogeneity means feature maps differ in both.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from hydra_env.perception.encoder import BEVEncoder
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.sparse import (ConvBNReLU2d, SparseConv3d, SparseConvBNReLU, SparseTensor, Voxels,
                                         batch_norm_rows, bn_scale_shift, voxelize)

__all__ = ["VFELayer", "VoxelFeatureEncoder", "VoxelNetEncoder", "VoxelNetRPN"]


class VFELayer(nn.Module):
    """Point-wise linear + BN + ReLU (``out_channels // 2``), voxel max, max concatenated to each point.

    The concatenation ``[point, voxel_max[voxel of point]]`` is never materialised: a layer takes
    it as the pair ``(point (M, h), voxel (V, h))`` and computes its linear map as
    ``point @ Wp + (voxel @ Wv)[voxel of point]`` - the same numbers, the voxel half at voxel rate
    (V ~ M / 10). The first layer takes plain point features (``voxel=None``). With ``last=True``
    (VoxelNet's final FCN) the linear map has all ``out_channels`` and only its voxel max is used.
    """

    def __init__(self, in_channels: int, out_channels: int, last: bool = False) -> None:
        super().__init__()
        if not last and out_channels % 2:
            raise ValueError(f"VFELayer out_channels must be even; got {out_channels}")
        self.last = last
        hidden = out_channels if last else out_channels // 2
        self.linear = nn.Linear(in_channels, hidden, bias=False)
        self.norm = nn.BatchNorm1d(hidden, eps=1e-3, momentum=0.01)

    def forward(self, point: Tensor, voxel: Tensor | None, vox: Voxels) -> tuple[Tensor, Tensor]:
        """``(point features, voxel max)`` of this layer.

        The linear map of ``[point, voxel[point_voxel]]`` is ``point @ Wp + (voxel @ Wv)[point_voxel]``.
        In eval BN is folded into ``W`` and the ops run in place on one ``(M, hidden)`` buffer.
        """
        w = self.linear.weight  # (hidden, in)
        half = point.shape[1]
        if self.training:
            h = point @ w[:, :half].t()
            if voxel is not None:
                h = h + (voxel @ w[:, half:].t()).index_select(0, vox.point_voxel)
            pointwise = torch.relu(batch_norm_rows(self.norm, h))
        else:
            scale, shift = bn_scale_shift(self.norm)
            w = w * scale[:, None]
            if voxel is None:
                pointwise = torch.addmm(shift, point, w.t())
            else:
                pointwise = torch.addmm(shift, voxel, w[:, half:].t()).index_select(0, vox.point_voxel)
                pointwise.addmm_(point, w[:, :half].t())
            pointwise.relu_()
        return pointwise, vox.max(pointwise)


class VoxelFeatureEncoder(nn.Module):
    """Decorated points -> stacked VFE layers -> one feature per voxel ``(V, channels[-1])``."""

    num_point_features = 8

    def __init__(self, grid: BEVGrid, channels: tuple[int, ...] = (32, 64, 64)) -> None:
        super().__init__()
        self.grid = grid
        dims = (self.num_point_features, *channels)
        self.layers = nn.ModuleList([VFELayer(dims[i], dims[i + 1], last=i == len(channels) - 1)
                                     for i in range(len(channels))])
        self.out_channels = channels[-1]

    def decorate(self, vox: Voxels) -> Tensor:
        """``(M, 8)`` point features (offsets are translation-invariant; absolute x/y are not used)."""
        g = self.grid
        xyz = vox.points[:, :3]
        size = torch.tensor([g.cell, g.cell, g.cell_z])
        to_centre = (xyz - vox.centres(g).index_select(0, vox.point_voxel)) / size
        to_mean = xyz - vox.mean(xyz).index_select(0, vox.point_voxel)
        height = (xyz[:, 2:3] - g.z_min) / (g.z_max - g.z_min)
        return torch.cat([to_centre, to_mean, height, vox.points[:, 3:4]], dim=1)

    def forward(self, vox: Voxels) -> Tensor:
        """``(V, out_channels)`` learned features of the voxels of ``vox``."""
        point, voxel = self.decorate(vox), None
        for layer in self.layers:
            point, voxel = layer(point, voxel, vox)
        assert voxel is not None
        return voxel


class VoxelNetRPN(nn.Module):
    """VoxelNet's RPN, small: a stride-1 block, a stride-2 and a stride-4 block (upsampled), concatenated.

    The stride-4 block (4.8 m cells at 20 x 20) lets the head see a whole truck; without it truck
    length regresses to the class mean.
    """

    def __init__(self, in_channels: int, out_channels: int = 96, mid_channels: int = 96) -> None:
        super().__init__()
        half = out_channels // 2
        quarter = (out_channels - half) // 2
        self.block1 = ConvBNReLU2d(in_channels, half)
        self.block2 = nn.Sequential(ConvBNReLU2d(in_channels, mid_channels, stride=2),
                                    ConvBNReLU2d(mid_channels, mid_channels))
        self.block3 = nn.Sequential(ConvBNReLU2d(mid_channels, mid_channels, stride=2),
                                    ConvBNReLU2d(mid_channels, mid_channels))
        self.up2 = ConvBNReLU2d(mid_channels, quarter, kernel_size=2, stride=2, transposed=True)
        self.up3 = ConvBNReLU2d(mid_channels, out_channels - half - quarter, kernel_size=4, stride=4, transposed=True)
        self.out_channels = out_channels

    def forward(self, x: Tensor) -> Tensor:
        """``(B, C_in, 80, 80)`` BEV map -> ``F`` ``(B, out_channels, 80, 80)``."""
        x2 = self.block2(x)
        return torch.cat([self.block1(x), self.up2(x2), self.up3(self.block3(x2))], dim=1)


class VoxelNetEncoder(BEVEncoder):
    """VoxelNet: ``F`` = 96 channels at 1.2 m (80 x 80) from 0.4 x 0.4 x 3 m voxels."""

    arch = "voxelnet"

    def __init__(self, voxel: float = 0.4, voxel_z: float = 3.0, vfe_channels: tuple[int, ...] = (32, 64, 64),
                 middle_channels: int = 64, out_channels: int = 96, bev_stride: int = 3) -> None:
        super().__init__()
        self.input_grid = BEVGrid(cell=voxel, cell_z=voxel_z)
        if self.input_grid.nx % bev_stride or self.input_grid.ny % bev_stride:
            raise ValueError(f"bev_stride {bev_stride} does not divide the {self.input_grid.nx}-cell grid")
        self.voxel_size = (voxel, voxel, voxel_z)
        self.vfe = VoxelFeatureEncoder(self.input_grid, vfe_channels)
        block = (self.input_grid.nz, bev_stride, bev_stride)  # all z bins, bev_stride^2 cells
        self.middle = SparseConvBNReLU(SparseConv3d(self.vfe.out_channels, middle_channels, block, stride=block))
        self.rpn = VoxelNetRPN(middle_channels, out_channels)
        self.out_channels = out_channels
        self.out_grid = BEVGrid(cell=round(voxel * bev_stride, 6))

    def sparse_input(self, points: list[Tensor]) -> SparseTensor:
        """Stage 1: voxelise the batch and encode each voxel with the VFE stack."""
        vox = voxelize(points, self.input_grid)
        return SparseTensor(vox.coords, self.vfe(vox), vox.spatial_shape, vox.batch_size)

    def bev_backbone(self, x: SparseTensor) -> Tensor:
        """Stage 3: the middle conv's sparse BEV map ``x`` (z collapsed) -> dense map -> RPN -> ``F``."""
        return self.rpn(x.to_bev())

    def forward(self, points: list[Tensor]) -> Tensor:
        """Point clouds ``(N_i, 4)`` (base frame) -> ``F`` ``(B, 96, 80, 80)``."""
        return self.bev_backbone(self.middle(self.sparse_input(points)))
