"""SE(2) / SE(3) rigid transforms for poses, points and boxes (vectorised numpy, float64).

A pose ``(x, y, yaw)`` is the pose of frame B expressed in frame A: it maps points from B to A
(``p_A = R(yaw) p_B + t``). Every function accepts batches with leading dimensions and returns
float64; yaw is always wrapped to ``(-pi, pi]``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "wrap_angle",
    "se2_to_matrix",
    "matrix_to_se2",
    "se2_compose",
    "se2_inverse",
    "se2_relative",
    "se2_transform_points",
    "transform_boxes",
    "se3_from_pose",
    "se3_inverse",
    "se3_compose",
    "se3_transform_points",
]


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to ``(-pi, pi]`` (pi stays pi, -pi becomes pi), so equal headings compare equal."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # in [-pi, pi)
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def _as_poses(pose: np.ndarray, name: str = "pose") -> np.ndarray:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3) as (x, y, yaw); got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains NaN or inf: {p}")
    return p


def se2_to_matrix(pose: np.ndarray) -> np.ndarray:
    """``(..., 3)`` poses to ``(..., 3, 3)`` homogeneous matrices."""
    p = _as_poses(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    m = np.zeros(p.shape[:-1] + (3, 3))
    m[..., 0, 0], m[..., 0, 1], m[..., 0, 2] = c, -s, p[..., 0]
    m[..., 1, 0], m[..., 1, 1], m[..., 1, 2] = s, c, p[..., 1]
    m[..., 2, 2] = 1.0
    return m


def matrix_to_se2(matrix: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` homogeneous matrices to ``(..., 3)`` poses (yaw wrapped)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrix must have shape (..., 3, 3); got shape {m.shape}")
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return np.stack([m[..., 0, 2], m[..., 1, 2], wrap_angle(yaw)], axis=-1)


def se2_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Compose ``a ∘ b``: if ``b`` is frame C in B and ``a`` is frame B in A, the result is C in A."""
    a, b = _as_poses(a, "a"), _as_poses(b, "b")
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def se2_inverse(pose: np.ndarray) -> np.ndarray:
    """Inverse pose: if ``pose`` is B in A, the result is A in B."""
    p = _as_poses(pose)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    x = -(c * p[..., 0] + s * p[..., 1])
    y = s * p[..., 0] - c * p[..., 1]
    return np.stack([x, y, wrap_angle(-p[..., 2])], axis=-1)


def se2_relative(reference: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Pose of ``other`` in the frame of ``reference`` (both given in a common frame): ``ref⁻¹ ∘ other``."""
    return se2_compose(se2_inverse(reference), other)


def se2_transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``(N, >=2)`` points from frame B to frame A with ``pose`` (B in A); extra columns pass through."""
    p = _as_poses(pose)
    if p.shape != (3,):
        raise ValueError(f"pose must be a single (3,) pose here; got shape {p.shape}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (N, >=2); got shape {pts.shape}")
    c, s = np.cos(p[2]), np.sin(p[2])
    out = pts.copy()
    out[:, 0] = c * pts[:, 0] - s * pts[:, 1] + p[0]
    out[:, 1] = s * pts[:, 0] + c * pts[:, 1] + p[1]
    return out


def transform_boxes(boxes: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Map ``(N, 7)`` boxes ``x, y, z, l, w, h, yaw`` from frame B to frame A with ``pose`` (B in A).

    Centres move rigidly, sizes stay, yaw gains the pose's yaw and is wrapped to ``(-pi, pi]``.
    Columns past the seventh (e.g. scores) pass through unchanged.
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must have shape (N, 7); got shape {b.shape}")
    out = se2_transform_points(pose, b)
    out[:, 6] = wrap_angle(b[:, 6] + float(np.asarray(pose, dtype=np.float64)[2]))
    return out


def se3_from_pose(x: float, y: float, z: float, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``4x4`` homogeneous transform from a position and ZYX Euler angles (yaw about z first)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    m = np.eye(4)
    m[:3, :3] = np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )
    m[:3, 3] = (x, y, z)
    return m


def _as_se3(m: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(m, dtype=np.float64)
    if t.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4); got shape {t.shape}")
    return t


def se3_inverse(transform: np.ndarray) -> np.ndarray:
    """Inverse of ``(..., 4, 4)`` rigid transforms, using ``R^T`` (no general matrix inverse)."""
    t = _as_se3(transform, "transform")
    rot_t = np.swapaxes(t[..., :3, :3], -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def se3_compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Compose ``a ∘ b`` of ``(..., 4, 4)`` rigid transforms."""
    return _as_se3(a, "a") @ _as_se3(b, "b")


def se3_transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``(N, >=3)`` points with a ``4x4`` transform; extra columns (intensity) pass through."""
    t = _as_se3(transform, "transform")
    if t.shape != (4, 4):
        raise ValueError(f"transform must be a single (4, 4) matrix here; got shape {t.shape}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3); got shape {pts.shape}")
    out = pts.copy()
    out[:, :3] = pts[:, :3] @ t[:3, :3].T + t[:3, 3]
    return out
