"""Voxel / BEV grids: the point-cloud range and cell sizes a model sees, and its feature-map grid.

All detectors work in the agent's *base frame*: the SE(2) pose frame of the agent at ground level
(x forward, y left, z up from the ground). Scans are stored in the sensor frame, so points are
lifted by the sensor height first (:func:`base_frame_points`). Every model shares the same metric
range, so boxes and feature maps of different models cover the same area; they differ in cell
size (resolution) and channels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = ["BEVGrid", "DETECTION_RANGE", "Z_RANGE", "base_frame_points", "crop_to_range", "range_mask"]

Points = TypeVar("Points", np.ndarray, "torch.Tensor")
"""A point cloud ``(N, >= 3)``: a numpy array or a torch tensor (the crop works on both alike)."""

DETECTION_RANGE: tuple[float, float, float, float] = (-48.0, -48.0, 48.0, 48.0)
"""``x_min, y_min, x_max, y_max`` of every model's input and feature maps (metres, base frame)."""

Z_RANGE: tuple[float, float] = (-1.0, 5.0)
"""``z_min, z_max`` above ground of the points a model uses (trucks are at most 3.8 m tall)."""


@dataclass(frozen=True)
class BEVGrid:
    """A regular grid over the detection range: ``cell`` metres in x/y, ``cell_z`` metres in z.

    Cell ``(iy, ix)`` covers ``[x_min + ix * cell, x_min + (ix + 1) * cell)`` and likewise in y; a
    BEV map of this grid is a tensor ``(C, ny, nx)`` (rows are y, columns x).
    """

    cell: float
    cell_z: float = Z_RANGE[1] - Z_RANGE[0]
    x_min: float = DETECTION_RANGE[0]
    y_min: float = DETECTION_RANGE[1]
    x_max: float = DETECTION_RANGE[2]
    y_max: float = DETECTION_RANGE[3]
    z_min: float = Z_RANGE[0]
    z_max: float = Z_RANGE[1]

    def __post_init__(self) -> None:
        for name in ("cell", "cell_z"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"BEVGrid.{name} must be a positive number; got {v!r}")
        if not (self.x_max > self.x_min and self.y_max > self.y_min and self.z_max > self.z_min):
            raise ValueError(f"BEVGrid range is empty: {self}")
        for axis, extent, size in (("x", self.x_max - self.x_min, self.cell), ("y", self.y_max - self.y_min, self.cell),
                                   ("z", self.z_max - self.z_min, self.cell_z)):
            n = extent / size
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"BEVGrid: {axis} extent {extent} m is not a multiple of the cell size {size} m")

    @property
    def nx(self) -> int:
        return int(round((self.x_max - self.x_min) / self.cell))

    @property
    def ny(self) -> int:
        return int(round((self.y_max - self.y_min) / self.cell))

    @property
    def nz(self) -> int:
        return int(round((self.z_max - self.z_min) / self.cell_z))

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(nz, ny, nx)``, the layout of a dense voxel tensor."""
        return self.nz, self.ny, self.nx

    def downsample(self, stride: int) -> BEVGrid:
        """The grid of a feature map ``stride`` times coarser in x/y (same range, z collapsed)."""
        if stride < 1 or self.nx % stride or self.ny % stride:
            raise ValueError(f"BEVGrid: stride {stride} does not divide the grid {self.ny}x{self.nx}")
        return BEVGrid(self.cell * stride, self.z_max - self.z_min, self.x_min, self.y_min, self.x_max,
                       self.y_max, self.z_min, self.z_max)

    def voxel_coords(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` int64 voxel indices ``(iz, iy, ix)`` of points already cropped to the range."""
        idx = np.empty((len(points), 3), dtype=np.int64)
        idx[:, 0] = np.floor((points[:, 2] - self.z_min) / self.cell_z)
        idx[:, 1] = np.floor((points[:, 1] - self.y_min) / self.cell)
        idx[:, 2] = np.floor((points[:, 0] - self.x_min) / self.cell)
        np.clip(idx, 0, np.array([self.nz - 1, self.ny - 1, self.nx - 1]), out=idx)
        return idx

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """x centres ``(nx,)`` and y centres ``(ny,)`` of the BEV cells."""
        xs = self.x_min + (np.arange(self.nx) + 0.5) * self.cell
        ys = self.y_min + (np.arange(self.ny) + 0.5) * self.cell
        return xs, ys

    def contains_xy(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: x/y inside the range (half-open at the max edge)."""
        return (xy[:, 0] >= self.x_min) & (xy[:, 0] < self.x_max) & (xy[:, 1] >= self.y_min) & (xy[:, 1] < self.y_max)


def base_frame_points(points: np.ndarray, sensor_height: float) -> np.ndarray:
    """Sensor-frame scan points ``(N, 4)`` lifted to the agent's ground-level base frame (float32)."""
    out = np.array(points, dtype=np.float32, copy=True)
    if out.ndim != 2 or out.shape[1] != 4:
        raise ValueError(f"points must have shape (N, 4) as x, y, z, intensity; got {out.shape}")
    out[:, 2] += np.float32(sensor_height)
    return out


def range_mask(points: Points, grid: BEVGrid) -> Points:
    """``(N,)`` bool: the points inside the grid's x/y/z range, half-open at the max edges (NaN: out).

    The one bounds rule of every crop: numpy arrays and torch tensors take the same comparisons.
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    return ((x >= grid.x_min) & (x < grid.x_max) & (y >= grid.y_min) & (y < grid.y_max)
            & (z >= grid.z_min) & (z < grid.z_max))


def crop_to_range(points: Points, grid: BEVGrid) -> Points:
    """The rows of ``points`` inside the grid's x/y/z range (:func:`range_mask`; the rest no model can see)."""
    return points[range_mask(points, grid)]
