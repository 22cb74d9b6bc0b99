"""Warp a collaborator's BEV feature map into the ego's BEV grid (SE(2) resampling).

Conventions (see :mod:`hydra_env.perception.grid`): a BEV map is ``(C, ny, nx)``; row ``iy`` is the
cell with centre ``y = y_min + (iy + 0.5) * cell`` and column ``ix`` the one with centre
``x = x_min + (ix + 0.5) * cell``, so rows run along +y and columns along +x, with no flip.

A relative pose ``T = (x, y, yaw)`` is the sender's base frame expressed in the ego's base frame
(as in :mod:`hydra_env.geometry.transforms`): ``p_ego = R(yaw) p_sender + t``. The warped map at
the ego cell with metric centre ``p_ego`` takes the sender's (bilinear) value at
``p_sender = T^-1 p_ego = R(yaw)^T (p_ego - t)``; points outside the sender's range read zero.

``grid_sample`` works in normalised coordinates: with ``align_corners=False``, column ``ix`` of a
width-``nx`` map is at ``u = (2 ix + 1) / nx - 1``, i.e. ``x = c_x + h_x u`` with range centre
``c_x = (x_min + x_max) / 2`` and half-extent ``h_x = (x_max - x_min) / 2`` (same for ``v`` and
y). Writing ``c = (c_x, c_y)`` and ``D = diag(h_x, h_y)``, ``p = c + D n``, so the sampling map from
ego normalised coordinates ``n_e`` to sender normalised coordinates is the affine map

    n_s = D^-1 R^T D n_e + D^-1 (R^T (c - t) - c),

which is the ``(2, 3)`` matrix ``theta`` handed to ``affine_grid``. Sender and ego use the same grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from hydra_env.perception.grid import BEVGrid

__all__ = ["pose_to_theta", "sampling_grid", "warp_mask", "warp_to_ego"]

PoseLike = torch.Tensor | np.ndarray | Sequence[Sequence[float]]


def _as_pose_tensor(rel_poses: PoseLike, device: torch.device | None = None) -> torch.Tensor:
    """``(B, 3)`` float64 tensor of poses (keeps autograd history if a tensor is given)."""
    if isinstance(rel_poses, torch.Tensor):
        p = rel_poses.to(device=device, dtype=torch.float64)
    else:
        p = torch.as_tensor(np.asarray(rel_poses, dtype=np.float64), device=device)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"rel_poses must have shape (B, 3) as (x, y, yaw); got {tuple(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError("rel_poses contains NaN or inf")
    return p


def pose_to_theta(grid: BEVGrid, rel_poses: PoseLike) -> torch.Tensor:
    """``(B, 2, 3)`` float64 ``affine_grid`` matrices mapping ego to sender normalised coordinates.

    ``theta = [D^-1 R^T D | D^-1 (R^T (c - t) - c)]`` (see the module docstring); differentiable in
    ``rel_poses`` when that is a tensor that requires grad.
    """
    p = _as_pose_tensor(rel_poses)
    cx, cy = 0.5 * (grid.x_min + grid.x_max), 0.5 * (grid.y_min + grid.y_max)
    hx, hy = 0.5 * (grid.x_max - grid.x_min), 0.5 * (grid.y_max - grid.y_min)
    cos, sin = torch.cos(p[:, 2]), torch.sin(p[:, 2])
    dx, dy = cx - p[:, 0], cy - p[:, 1]  # c - t
    qx, qy = cos * dx + sin * dy, -sin * dx + cos * dy  # R^T (c - t)
    row_x = torch.stack([cos, sin * (hy / hx), (qx - cx) / hx], dim=1)
    row_y = torch.stack([-sin * (hx / hy), cos, (qy - cy) / hy], dim=1)
    return torch.stack([row_x, row_y], dim=1)


def sampling_grid(grid: BEVGrid, rel_poses: PoseLike, dtype: torch.dtype = torch.float32,
                  device: torch.device | None = None) -> torch.Tensor:
    """``(B, ny, nx, 2)`` sender-map normalised coordinates ``(u, v)`` read by each ego cell.

    Built in float64 and cast, so that cell centres that map onto cell centres (translations by
    whole cells, quarter turns) sample them to float32 precision.
    """
    theta = pose_to_theta(grid, rel_poses).to(device=device)
    g = F.affine_grid(theta, [theta.shape[0], 1, grid.ny, grid.nx], align_corners=False)
    return g.to(dtype)


def warp_to_ego(features: torch.Tensor, grid: BEVGrid, rel_poses: PoseLike) -> torch.Tensor:
    """Resample senders' maps ``(B, C, ny, nx)`` into the ego's grid: ``out(p) = F(T_b^-1 p)``.

    Bilinear, zeros outside the sender's range, ``align_corners=False``. ``rel_poses[b]`` is
    sender ``b``'s base frame in the ego's base frame. Differentiable in ``features`` (and in
    ``rel_poses`` when it is a tensor requiring grad).
    """
    _check_map(features, grid)
    if len(features) != len(rel_poses):
        raise ValueError(f"warp_to_ego: {len(features)} maps but {len(rel_poses)} poses")
    g = sampling_grid(grid, rel_poses, features.dtype, features.device)
    return F.grid_sample(features, g, mode="bilinear", padding_mode="zeros", align_corners=False)


def warp_mask(grid: BEVGrid, rel_poses: PoseLike, dtype: torch.dtype = torch.float32,
              device: torch.device | None = None) -> torch.Tensor:
    """``(B, 1, ny, nx)`` 0/1 mask of ego cells whose centre ``T^-1 p`` lies inside the sender's range.

    This is where :func:`warp_to_ego` reads sender data rather than padding; cells within half a
    cell of the border blend with the zero padding but still count as valid. No gradient.
    """
    with torch.no_grad():
        g = sampling_grid(grid, rel_poses, torch.float64, device)
        inside = (g.abs() <= 1.0).all(dim=-1)
    return inside.unsqueeze(1).to(dtype)


def _check_map(features: torch.Tensor, grid: BEVGrid) -> None:
    """Raise unless ``features`` is a ``(B, C, ny, nx)`` map of ``grid``."""
    if features.ndim != 4 or tuple(features.shape[2:]) != (grid.ny, grid.nx):
        raise ValueError(f"features must have shape (B, C, {grid.ny}, {grid.nx}) for grid cell "
                         f"{grid.cell} m; got {tuple(features.shape)}")
