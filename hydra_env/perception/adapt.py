"""The naive, metadata-blind feature adapter: make any agent's BEV map *fit* the ego's model.

Architecture-heterogeneous senders produce maps of other shapes (cell size, channels). The
cheapest way to push them through the ego's fusion net anyway is to resample them onto the ego's
grid and pad / cut channels, with no learning: shapes then match but the channel semantics do
not, which is exactly the contamination the paper's domain classifier is meant to avoid. This is
the baseline behaviour of "fuse everyone at the feature level".

Resampling is bilinear at the target cell centres, in metric coordinates, with
``align_corners=False`` and edge clamping inside the source range (for the same range this equals
``F.interpolate(mode="bilinear", align_corners=False)``), and zeros outside the source range.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from hydra_env.perception.grid import BEVGrid
from hydra_env.perception.types import ModelInfo

__all__ = ["adapt", "adapt_to", "match_channels", "resample_grid", "same_xy_grid"]


def adapt(features: torch.Tensor, source_grid: BEVGrid, target_channels: int, target_grid: BEVGrid) -> torch.Tensor:
    """Resample ``(C, H, W)`` / ``(B, C, H, W)`` maps of ``source_grid`` onto ``target_grid`` and
    zero-pad or cut to ``target_channels``. Returns ``features`` itself when nothing changes."""
    if target_channels < 1:
        raise ValueError(f"adapt: target_channels must be >= 1; got {target_channels}")
    single = features.ndim == 3
    x = features.unsqueeze(0) if single else features
    if x.ndim != 4 or tuple(x.shape[2:]) != (source_grid.ny, source_grid.nx):
        raise ValueError(f"adapt: features must be (C, {source_grid.ny}, {source_grid.nx}) or (B, C, "
                         f"{source_grid.ny}, {source_grid.nx}) for the source grid; got {tuple(features.shape)}")
    out = match_channels(resample_grid(x, source_grid, target_grid), target_channels)
    if out is x:
        return features
    return out.squeeze(0) if single else out


def adapt_to(features: torch.Tensor, source_info: ModelInfo, target_info: ModelInfo) -> torch.Tensor:
    """:func:`adapt` from the sender's announced feature grid / channels to the receiver's."""
    if features.shape[-3] != source_info.feature_channels:
        raise ValueError(f"adapt_to: {source_info.name} announces {source_info.feature_channels} channels; "
                         f"got a map with {features.shape[-3]}")
    return adapt(features, source_info.feature_grid, target_info.feature_channels, target_info.feature_grid)


def same_xy_grid(a: BEVGrid, b: BEVGrid) -> bool:
    """Whether two grids have the same x/y cells (``cell_z`` and z range do not matter for BEV maps)."""
    return (a.cell, a.x_min, a.y_min, a.x_max, a.y_max) == (b.cell, b.x_min, b.y_min, b.x_max, b.y_max)


def resample_grid(x: torch.Tensor, source_grid: BEVGrid, target_grid: BEVGrid) -> torch.Tensor:
    """Bilinear resampling of ``(B, C, ny_s, nx_s)`` onto the target grid's cell centres (metric).

    Inside the source range the edge cells are clamped (a constant map stays constant up to the
    border); target cells whose centre is outside the source range are zero. ``x`` itself when the
    grids match.
    """
    if same_xy_grid(source_grid, target_grid):
        return x
    coords, inside = _source_coords(source_grid, target_grid, x.device)
    g = coords.to(x.dtype).unsqueeze(0).expand(x.shape[0], -1, -1, -1)
    out = F.grid_sample(x, g, mode="bilinear", padding_mode="border", align_corners=False)
    if inside is not None:
        out = out * inside.to(x.dtype)
    return out


def match_channels(x: torch.Tensor, channels: int) -> torch.Tensor:
    """``(B, C, H, W)`` cut to the first ``channels`` channels or zero-padded up to them (``x`` if equal)."""
    c = x.shape[1]
    if c == channels:
        return x
    if c > channels:
        return x[:, :channels]
    return F.pad(x, (0, 0, 0, 0, 0, channels - c))


def _source_coords(source: BEVGrid, target: BEVGrid, device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Source normalised ``(u, v)`` of every target cell centre ``(ny_t, nx_t, 2)``, and the
    ``(ny_t, nx_t)`` mask of centres inside the source range (``None`` when all are)."""
    xs = target.x_min + (torch.arange(target.nx, dtype=torch.float64, device=device) + 0.5) * target.cell
    ys = target.y_min + (torch.arange(target.ny, dtype=torch.float64, device=device) + 0.5) * target.cell
    u = (xs - 0.5 * (source.x_min + source.x_max)) / (0.5 * (source.x_max - source.x_min))
    v = (ys - 0.5 * (source.y_min + source.y_max)) / (0.5 * (source.y_max - source.y_min))
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    coords = torch.stack([uu, vv], dim=-1)
    inside = (uu.abs() <= 1.0) & (vv.abs() <= 1.0)
    return coords, (None if bool(inside.all()) else inside[None, None])
