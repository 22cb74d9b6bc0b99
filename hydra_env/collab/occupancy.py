"""What the ego's own LiDAR says about a claimed box: rays that passed through it, points that hit it.

The occupancy-consistency idea of CAD (Zhang et al., USENIX Security 2024) on our scans: a LiDAR
ray that reaches a point travels through free space, so a box claimed where the ego's rays passed
at body height, and which none of the ego's points hit, cannot be there. Per BEV cell of a square
grid around the ego (``extent`` metres each way, ``cell`` metres), :func:`ray_evidence` counts

* ``passes``: samples of the ego's rays (every ``cell / 2`` metres along each ray, up to its point)
  at a height inside the body band ``[low, high]``: a vehicle or pedestrian standing there would have
  stopped the ray;
* ``hits``: the ego's points inside the band (something is there).

:func:`box_evidence` sums both over each box's footprint. A region the ego cannot see (occluded,
out of range) has neither, so it never speaks against a box.
"""

from __future__ import annotations

import numpy as np

from hydra_env.geometry.iou import box_corners_bev

__all__ = ["BODY_BAND", "EVIDENCE_CELL", "SELF_RADIUS", "RayEvidence", "box_evidence", "evidence_cells",
           "free_space_conflicts", "pass_density", "ray_evidence"]

EVIDENCE_CELL = 0.5
"""Cell size (metres) of the env's ray evidence (``EnvConfig.observe_ray_evidence``)."""

BODY_BAND = (0.3, 1.4)
"""Heights (metres above the ground) at which a ray would have hit a car or a pedestrian."""

BOX_FILTER_DENSITY = 5.0
"""The ``occupancy_filter`` defense's threshold (``EnvConfig.occupancy_filter``, ray samples per cell
that crossed a final box none of the ego's points hit). Set on the threshold worlds 9100-9102 at
sigma 0.4 from box counts, before any bench or held-out run: it removes 54 of 60 spoofed ghosts and
4 of 1370 boxes within 2 m of an object (attack-free: 2 of 1353). A ghost 5-30 m ahead is crossed by
few rays at body height (6-11 samples per cell beyond 25 m), so the guard's 150 (a DROP decision
on a collaborator's worst box) kept 42 of them (``docs/attacks.md``)."""

RayEvidence = tuple[np.ndarray, np.ndarray]
"""``(passes, hits)``: two ``(n, n)`` int32 grids, row ``iy`` and column ``ix`` of the cell."""


def evidence_cells(extent: float, cell: float = EVIDENCE_CELL) -> int:
    """Cells per side of the evidence grid of ``extent`` metres each way."""
    return int(round(2 * extent / cell))


def _cells(xy: np.ndarray, cell: float, extent: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = int(round(2 * extent / cell))
    ix = np.floor((xy[:, 0] + extent) / cell).astype(np.int64)
    iy = np.floor((xy[:, 1] + extent) / cell).astype(np.int64)
    ok = (ix >= 0) & (ix < n) & (iy >= 0) & (iy < n)
    return ix, iy, ok


SELF_RADIUS = 3.0
"""Metres around the sensor where no pass is counted: the scanning vehicle's own body (a box claimed
on the ego itself is not evidence of anything)."""


def ray_evidence(points: np.ndarray, sensor_height: float, cell: float = 0.5, extent: float = 48.0,
                 band: tuple[float, float] = BODY_BAND, self_radius: float = SELF_RADIUS) -> RayEvidence:
    """``(passes, hits)`` of a scan's base-frame points ``(P, >=3)`` (ground at z = 0) seen from a
    sensor ``sensor_height`` metres above the base origin (module docstring); no passes within
    ``self_radius`` of the sensor."""
    if cell <= 0 or extent <= 0:
        raise ValueError(f"ray_evidence: cell and extent must be > 0; got cell={cell}, extent={extent}")
    n = int(round(2 * extent / cell))
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    passes = np.zeros(n * n, dtype=np.int64)
    hits = np.zeros(n * n, dtype=np.int64)
    low, high = band
    body = (pts[:, 2] >= low) & (pts[:, 2] <= high)
    ix, iy, ok = _cells(pts[body, :2], cell, extent)
    np.add.at(hits, iy[ok] * n + ix[ok], 1)
    dist = np.hypot(pts[:, 0], pts[:, 1])
    steps = np.floor(dist / (cell / 2)).astype(np.int64)  # samples strictly before the point
    if steps.sum() > 0:
        ray = np.repeat(np.arange(len(pts)), steps)
        first = np.cumsum(steps) - steps
        k = np.arange(len(ray)) - np.repeat(first, steps)  # 0 .. steps - 1 along each ray
        t = (k + 0.5) * (cell / 2) / np.maximum(dist[ray], 1e-9)  # fraction of the way to the point
        z = sensor_height + t * (pts[ray, 2] - sensor_height)
        along = t * dist[ray]
        keep = (z >= low) & (z <= high) & (along < dist[ray] - cell) & (along >= self_radius)  # short of the hit
        xy = pts[ray[keep], :2] * t[keep, None]
        jx, jy, ok2 = _cells(xy, cell, extent)
        np.add.at(passes, jy[ok2] * n + jx[ok2], 1)
    return passes.reshape(n, n).astype(np.int32), hits.reshape(n, n).astype(np.int32)


def box_evidence(boxes: np.ndarray, evidence: RayEvidence, cell: float = 0.5,
                 extent: float = 48.0) -> tuple[np.ndarray, np.ndarray]:
    """Per box ``(K, 7)`` (ego frame): the ray passes and the hits summed over the cells whose centre
    lies inside its BEV footprint (``(K,)`` int64 each)."""
    passes, hits = evidence
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    out_p, out_h = np.zeros(len(b), dtype=np.int64), np.zeros(len(b), dtype=np.int64)
    if len(b) == 0:
        return out_p, out_h
    n = passes.shape[0]
    corners = box_corners_bev(b)  # (K, 4, 2)
    lo = np.floor((corners.min(axis=1) + extent) / cell).astype(np.int64)  # (K, 2) first cell x, y
    span = int(np.ceil((corners.max(axis=1) - corners.min(axis=1)).max() / cell)) + 2
    off = np.arange(span)
    jx = lo[:, 0, None, None] + off[None, None, :]  # (K, 1, S)
    jy = lo[:, 1, None, None] + off[None, :, None]  # (K, S, 1)
    cx, cy = (jx + 0.5) * cell - extent - b[:, 0, None, None], (jy + 0.5) * cell - extent - b[:, 1, None, None]
    c, s = np.cos(b[:, 6])[:, None, None], np.sin(b[:, 6])[:, None, None]
    u, v = c * cx + s * cy, -s * cx + c * cy  # cell centres in each box's frame
    inside = (np.abs(u) <= b[:, 3, None, None] / 2) & (np.abs(v) <= b[:, 4, None, None] / 2)
    jx, jy = np.broadcast_to(jx, inside.shape), np.broadcast_to(jy, inside.shape)
    inside &= (jx >= 0) & (jx < n) & (jy >= 0) & (jy < n)
    flat = np.where(inside, np.clip(jy, 0, n - 1) * n + np.clip(jx, 0, n - 1), 0)
    out_p = np.where(inside, passes.reshape(-1)[flat], 0).sum(axis=(1, 2)).astype(np.int64)
    out_h = np.where(inside, hits.reshape(-1)[flat], 0).sum(axis=(1, 2)).astype(np.int64)
    return out_p, out_h


def pass_density(boxes: np.ndarray, evidence: RayEvidence, cell: float = EVIDENCE_CELL,
                 extent: float = 48.0) -> tuple[np.ndarray, np.ndarray]:
    """Per box ``(K, 7)``: ray passes per ``cell``-sized cell of its footprint, and the hits in it."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    p, h = box_evidence(b, evidence, cell, extent)
    return p / np.maximum(b[:, 3] * b[:, 4] / cell**2, 1.0), h


def free_space_conflicts(boxes: np.ndarray, evidence: RayEvidence, threshold: float, extent: float,
                         cell: float = EVIDENCE_CELL) -> np.ndarray:
    """``(K,)`` bool: the boxes (ego frame) that none of the ego's points hit although at least
    ``threshold`` ray samples per cell crossed their footprint at body height (free space seen)."""
    density, hits = pass_density(boxes, evidence, cell, extent)
    return (density >= threshold) & (hits == 0)
