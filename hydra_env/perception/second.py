"""SECOND encoder: mean VFE on fine voxels, sparse 3D conv middle encoder, height compression, BEV RPN.

SECOND (Yan et al., 2018) voxelises finely, encodes each voxel by the mean of its points, runs
submanifold + strided sparse 3D convolutions (spconv) down to a coarse 3D volume, stacks its z
bins into channels ("height compression") and runs a 2D RPN backbone on that BEV map.

Here (CPU budget of ~22 ms per scan, pure-PyTorch sparse convs from :mod:`.sparse`):

* voxels 0.2 x 0.2 x 0.4 m over the shared range: grid 15 x 480 x 480 (the paper's 0.1 m is 8x the
  voxels; 0.2 m is still twice as fine as PointPillars' 0.4 m pillars);
* mean VFE, 6 features per voxel: mean point offset to the voxel centre (x, y, z, in voxel units),
  mean height above ground (normalised to the z range), mean intensity, log point count;
* middle encoder, each conv + BN + ReLU (BN folded in eval):
  subm 3^3 6->16 @0.2 m (15 x 480 x 480) | conv 2^3/s2 16->32, subm 3^3 32->32 @0.4 m (8 x 240^2) |
  conv 2^3/s2 32->48, subm 3^3 48->48 @0.8 m (4 x 120^2) | conv (4,1,1)/(4,1,1) 48->64 (height
  compression: the 4 z bins of each occupied cell -> 64 channels) -> BEV 64 x 120 x 120;
* RPN: the BEV map (stride 1), a stride-2 branch (2x2/s2 64->48, 3x3 48->48 at 60 x 60,
  2x2/s2 transposed up 48->32) and a stride-4 branch (2x2/s2 48->48, 3x3 48->48 at 30 x 30,
  4x4/s4 transposed up 48->32), concatenated: ``F`` = 128 channels at 0.8 m (120 x 120).

The down-sampling convs use kernel = stride (2, not SECOND's 3x3x3/s2) and the RPN has no dense
3x3 conv at 120 x 120: on two CPU cores those would each cost more than the whole sparse stage.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from hydra_env.perception.encoder import BEVEncoder
from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.sparse import (ConvBNReLU2d, SparseConv3d, SparseConvBNReLU, SparseTensor, SubMConv3d,
                                         Voxels, conv_output_shape, voxelize)

__all__ = ["MeanVFE", "SecondEncoder", "SecondMiddleEncoder", "SecondRPN"]


class MeanVFE(nn.Module):
    """Per-voxel mean features (no parameters): what SECOND's MeanVFE feeds the sparse convs.

    Absolute x/y are left out on purpose (the convs are translation-equivariant in x/y; height is
    not, so z is kept).
    """

    num_features = 6

    def __init__(self, grid: BEVGrid) -> None:
        super().__init__()
        self.grid = grid

    def forward(self, vox: Voxels) -> Tensor:
        """``(V, 6)`` features of the voxels of ``vox``."""
        g = self.grid
        mean = vox.mean(vox.points)  # (V, 4) x, y, z, intensity
        size = torch.tensor([g.cell, g.cell, g.cell_z])
        offset = (mean[:, :3] - vox.centres(g)) / size  # in [-0.5, 0.5)
        height = (mean[:, 2:3] - g.z_min) / (g.z_max - g.z_min)
        count = torch.log(vox.counts.to(torch.float32))[:, None] / math.log(32.0)
        return torch.cat([offset, height, mean[:, 3:4], count], dim=1)


class SecondMiddleEncoder(nn.Module):
    """Sparse 3D conv stack: 0.2 m -> 0.8 m in x/y (two stride-2 steps), 15 -> 1 z bins.

    Each level is a submanifold conv (spatial context on the active sites); the down-sampling
    convs have kernel = stride (2), so each site feeds exactly one coarser site (no dilation of
    the active set, one pair per site; MinkowskiNet-style) - the CPU budget's choice over
    SECOND's 3x3x3/s2 convs, which tripled the pairs and grew the coarse active set. The last conv
    (kernel = stride = the 4 remaining z bins) is the height compression: a learned linear map of
    the stacked z bins of each occupied BEV cell, i.e. SECOND's reshape + its RPN's first 1x1 mixing,
    evaluated only where the cell is occupied.
    """

    def __init__(self, in_channels: int, channels: tuple[int, int, int] = (16, 32, 48), out_channels: int = 64) -> None:
        super().__init__()
        c0, c1, c2 = channels
        self.layers = nn.ModuleList([
            SparseConvBNReLU(SubMConv3d(in_channels, c0, 3)),  # 0.2 x 0.2 x 0.4 m, 15 x 480 x 480
            SparseConvBNReLU(SparseConv3d(c0, c1, 2, stride=2, padding=(1, 0, 0))),  # z 15 -> 8
            SparseConvBNReLU(SubMConv3d(c1, c1, 3)),  # 0.4 x 0.4 x 0.8 m, 8 x 240 x 240
            SparseConvBNReLU(SparseConv3d(c1, c2, 2, stride=2)),  # z 8 -> 4
            SparseConvBNReLU(SubMConv3d(c2, c2, 3)),  # 0.8 x 0.8 x 1.6 m, 4 x 120 x 120
            SparseConvBNReLU(SparseConv3d(c2, out_channels, (4, 1, 1), stride=(4, 1, 1))),  # z 4 -> 1
        ])
        self.out_channels = out_channels

    def output_shape(self, shape: tuple[int, int, int]) -> tuple[int, int, int]:
        """Spatial shape after the stack."""
        for layer in self.layers:
            conv = layer.conv
            if isinstance(conv, SparseConv3d):
                shape = conv_output_shape(shape, conv.kernel_size, conv.stride, conv.padding)
        return shape

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Fine voxel features -> height-compressed sparse BEV map (one z bin, ``out_channels``)."""
        for layer in self.layers:
            x = layer(x)
        return x


class SecondRPN(nn.Module):
    """SECOND's RPN, small: the BEV map itself (stride 1), a stride-2 and a stride-4 branch, upsampled, concatenated.

    The stride-1 branch is the height-compressed sparse map (its 1x1 mixing is the middle encoder's
    last conv, on occupied cells only); the stride-2 branch (2x2/s2 down, 3x3 at 60 x 60) carries
    context across empty cells and the stride-4 branch (2x2/s2 down from it, 3x3 at 30 x 30, 3.2 m
    cells) sees a whole truck (up to 12 m), without which truck length regresses to the class mean.
    Dense 3x3 convs at 120 x 120 would cost ~5 ms each on the CPU budget.
    """

    def __init__(self, in_channels: int, channels: int = 64, up_channels: int = 64) -> None:
        super().__init__()
        self.block2 = nn.Sequential(ConvBNReLU2d(in_channels, channels, kernel_size=2, stride=2),
                                    ConvBNReLU2d(channels, channels))
        self.block3 = nn.Sequential(ConvBNReLU2d(channels, channels, kernel_size=2, stride=2),
                                    ConvBNReLU2d(channels, channels))
        half = up_channels // 2
        self.up2 = ConvBNReLU2d(channels, half, kernel_size=2, stride=2, transposed=True)
        self.up3 = ConvBNReLU2d(channels, up_channels - half, kernel_size=4, stride=4, transposed=True)
        self.out_channels = in_channels + up_channels

    def forward(self, x: Tensor) -> Tensor:
        """``(B, C_in, H, W)`` BEV map -> ``F`` ``(B, C_in + up_channels, H, W)``."""
        x2 = self.block2(x)
        return torch.cat([x, self.up2(x2), self.up3(self.block3(x2))], dim=1)

    def forward_into(self, out: Tensor) -> Tensor:
        """Inference: ``out[:, :C_in]`` already holds the BEV map; the up-sampled branches are written
        into ``out[:, C_in:]`` (no concatenation copy). Same numbers as :meth:`forward`."""
        c2, c3 = self.up2.bn.num_features, self.up3.bn.num_features
        c_in = out.shape[1] - c2 - c3
        x2 = self.block2(out[:, :c_in])
        self.up2(x2, out=out[:, c_in:c_in + c2])
        self.up3(self.block3(x2), out=out[:, c_in + c2:])
        return out


class SecondEncoder(BEVEncoder):
    """SECOND: ``F`` = 128 channels at 0.8 m (120 x 120) from 0.2 x 0.2 x 0.4 m voxels."""

    arch = "second"

    def __init__(self, voxel: float = 0.2, voxel_z: float = 0.4, middle_channels: tuple[int, int, int] = (16, 32, 48),
                 middle_out: int = 64, rpn_channels: int = 48, up_channels: int = 64) -> None:
        super().__init__()
        self.input_grid = BEVGrid(cell=voxel, cell_z=voxel_z)
        self.voxel_size = (voxel, voxel, voxel_z)
        self.vfe = MeanVFE(self.input_grid)
        self.middle = SecondMiddleEncoder(MeanVFE.num_features, middle_channels, middle_out)
        d, h, w = self.middle.output_shape(self.input_grid.shape)
        self.bev_shape = (self.middle.out_channels * d, h, w)
        self.rpn = SecondRPN(self.bev_shape[0], rpn_channels, up_channels)
        self.out_channels = self.rpn.out_channels
        self.out_grid = BEVGrid(cell=round(voxel * self.input_grid.nx / w, 6))

    def sparse_input(self, points: list[Tensor]) -> SparseTensor:
        """Stage 1: voxelise the batch and encode each voxel (mean VFE)."""
        vox = voxelize(points, self.input_grid)
        return SparseTensor(vox.coords, self.vfe(vox), vox.spatial_shape, vox.batch_size)

    def bev_backbone(self, x: SparseTensor) -> Tensor:
        """Stage 3: height-compressed sparse map ``x`` (the middle encoder's output) -> ``F``.

        In inference (eval, no autograd) ``F`` is assembled in place: the BEV map is scattered
        into its first channels and the RPN branch written after it (no concatenation copy, and
        ~11 MB fewer fresh buffers per scan, which glibc would otherwise page-fault in each time).
        """
        if self.training or torch.is_grad_enabled():
            return self.rpn(x.to_bev())
        c_bev, h, w = self.bev_shape
        out = x.features.new_zeros(x.batch_size, self.out_channels, h, w)
        x.to_bev(out=out[:, :c_bev])
        return self.rpn.forward_into(out)

    def forward(self, points: list[Tensor]) -> Tensor:
        """Point clouds ``(N_i, 4)`` (base frame) -> ``F`` ``(B, 128, 120, 120)``."""
        return self.bev_backbone(self.middle(self.sparse_input(points)))
