"""PointPillars encoder: pillar feature net over decorated points, scatter to BEV, 2D conv backbone.

Pillars are 0.4 m x 0.4 m over the full height (the paper's [0.4, 0.4, 30]; our z range is 6 m).
Each point is decorated with its offsets to the pillar's point mean and to the pillar centre
(9 features), passed through a shared linear + BN + ReLU (the PointNet), and max-pooled per pillar
with ``scatter_reduce`` over all points (no per-pillar point cap, no Python loop). The pseudo-image
(240 x 240) goes through a three-stage backbone (strides 2, 4 and 8; the coarsest gives the centre
cell of a 12 m truck a receptive field spanning the whole truck) whose stages are upsampled to
stride 2 and concatenated: the feature map ``F`` is 64 channels (32 + 16 + 16) at 0.8 m (120 x 120).
"""

from __future__ import annotations

import torch
from torch import nn

from hydra_env.perception.encoder import BEVEncoder
from hydra_env.perception.grid import BEVGrid, crop_to_range

__all__ = ["PointPillarsEncoder"]


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class PillarFeatureNet(nn.Module):
    """Decorate points, shared linear layer, max per pillar, scatter into a ``(B, C, ny, nx)`` image."""

    def __init__(self, grid: BEVGrid, channels: int = 32) -> None:
        super().__init__()
        self.grid = grid
        self.channels = channels
        self.linear = nn.Linear(9, channels, bias=False)
        self.norm = nn.BatchNorm1d(channels)

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        g = self.grid
        cells = g.ny * g.nx
        pts, pillar = [], []
        for b, p in enumerate(points):
            p = crop_to_range(p.float(), g)
            ix = ((p[:, 0] - g.x_min) / g.cell).long().clamp_(0, g.nx - 1)
            iy = ((p[:, 1] - g.y_min) / g.cell).long().clamp_(0, g.ny - 1)
            pts.append(p)
            pillar.append(b * cells + iy * g.nx + ix)
        device = self.linear.weight.device
        p = torch.cat(pts) if pts else torch.zeros(0, 4, device=device)
        key = torch.cat(pillar) if pillar else torch.zeros(0, dtype=torch.long, device=device)
        batch = len(points)
        image = p.new_zeros(batch * cells, self.channels)
        if len(p):
            uniq, inv = torch.unique(key, return_inverse=True)
            count = p.new_zeros(len(uniq)).index_add_(0, inv, p.new_ones(len(p)))
            mean = p.new_zeros(len(uniq), 3).index_add_(0, inv, p[:, :3]) / count[:, None]
            cell = uniq % cells
            cx = g.x_min + ((cell % g.nx).float() + 0.5) * g.cell
            cy = g.y_min + ((cell // g.nx).float() + 0.5) * g.cell
            deco = torch.cat([p, p[:, :3] - mean[inv], (p[:, 0] - cx[inv])[:, None], (p[:, 1] - cy[inv])[:, None]], 1)
            feat = torch.relu(self.norm(self.linear(deco)))
            pooled = feat.new_zeros(len(uniq), self.channels).scatter_reduce_(
                0, inv[:, None].expand(-1, self.channels), feat, "amax", include_self=False)
            image = image.index_copy(0, uniq, pooled)
        return image.view(batch, g.ny, g.nx, self.channels).permute(0, 3, 1, 2).contiguous()


class PointPillarsEncoder(BEVEncoder):
    """PointPillars: ``F`` = 64 channels at 0.8 m (120 x 120) over the detection range."""

    arch = "pointpillars"

    def __init__(self, pillar: float = 0.4, pfn_channels: int = 32, channels: tuple[int, int, int] = (32, 96, 128),
                 up_channels: tuple[int, int] = (16, 16)) -> None:
        super().__init__()
        self.input_grid = BEVGrid(cell=pillar)
        self.voxel_size = (pillar, pillar, self.input_grid.z_max - self.input_grid.z_min)
        self.pfn = PillarFeatureNet(self.input_grid, pfn_channels)
        c1, c2, c3 = channels
        u2, u3 = up_channels
        self.stage1 = nn.Sequential(_conv(pfn_channels, c1, stride=2), _conv(c1, c1))  # stride 2, 0.8 m
        self.stage2 = nn.Sequential(_conv(c1, c2, stride=2), _conv(c2, c2))  # stride 4, 1.6 m
        self.stage3 = nn.Sequential(_conv(c2, c3, stride=2), _conv(c3, c3))  # stride 8, 3.2 m: trucks fit in view
        self.up2 = _up(c2, u2, 2)
        self.up3 = _up(c3, u3, 4)
        self.out_channels = c1 + u2 + u3
        self.out_grid = self.input_grid.downsample(2)

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        x1 = self.stage1(self.pfn(points))
        x2 = self.stage2(x1)
        x3 = self.stage3(x2)
        return torch.cat([x1, self.up2(x2), self.up3(x3)], dim=1)


def _up(cin: int, cout: int, factor: int) -> nn.Sequential:
    return nn.Sequential(nn.ConvTranspose2d(cin, cout, factor, stride=factor, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))
