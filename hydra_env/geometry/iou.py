"""Rotated box overlap: BEV corners, rotated BEV / 3D IoU and greedy rotated NMS.

Boxes are ``(N, 7)`` arrays ``x, y, z, l, w, h, yaw`` (z at the box centre, ``l`` along the heading,
yaw CCW from +x); extra columns are ignored. BEV IoU uses the bottom-face rectangle in x/y, as
OpenCOOD/HEAL evaluate; 3D IoU multiplies the BEV intersection by the height overlap.

Everything is vectorised over box pairs. Pairs whose circumscribed circles do not overlap are zero
without further work; for the others the intersection area is integrated along the parts of each
rectangle's edges that lie inside the other (Green's theorem). Robustness measures (identical,
touching, near-identical float32 and swapped-l/w boxes have broken other implementations): each
pair is computed in float64 in the frame of one of its boxes, each edge crossing is computed once
and shared by the two boundary pieces that meet there, and areas and IoUs are clamped to their
valid ranges (the union with a floor, so zero-size boxes give 0, never NaN).
"""

from __future__ import annotations

import numpy as np

__all__ = ["bev_intersection_area", "bev_iou", "box_corners_bev", "iou_3d", "nms_bev"]

_CHUNK_PAIRS = 2048
"""Candidate pairs per batch: keeps the (4, 4, P) temporaries (256 KiB each) in cache."""

_UNION_FLOOR = np.finfo(np.float64).tiny
"""Smallest union divided by, so zero-size boxes give IoU 0 instead of NaN."""

# Corners of a unit box in its own frame, counter-clockwise: front-right, front-left, rear-left, rear-right.
_UNIT_CORNERS = np.array([[0.5, -0.5], [0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5]])
_NEXT = np.array([1, 2, 3, 0])
"""Index of each corner's successor: edge ``i`` runs from corner ``i`` to corner ``_NEXT[i]``."""


def box_corners_bev(boxes: np.ndarray) -> np.ndarray:
    """``(N, 4, 2)`` x/y corners of each box's bottom face, counter-clockwise from front-right."""
    b = _as_boxes(boxes, "boxes")
    cx, cy = _corners(b[:, 0], b[:, 1], b[:, 3], b[:, 4], np.cos(b[:, 6]), np.sin(b[:, 6]))
    return np.stack([cx.T, cy.T], axis=-1)


def bev_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, M)`` float64 areas of the BEV rectangle intersections of every pair of ``a`` and ``b``."""
    return _intersection_area(_as_boxes(a, "a"), _as_boxes(b, "b"))


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, M)`` float64 rotated BEV IoU of every pair of boxes of ``a`` and ``b``, in ``[0, 1]``."""
    return _bev_iou(_as_boxes(a, "a"), _as_boxes(b, "b"))


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, M)`` float64 3D IoU of every pair: BEV intersection x height overlap over the union volume."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    top = np.minimum(a[:, None, 2] + 0.5 * a[:, None, 5], b[None, :, 2] + 0.5 * b[None, :, 5])
    bottom = np.maximum(a[:, None, 2] - 0.5 * a[:, None, 5], b[None, :, 2] - 0.5 * b[None, :, 5])
    inter = _intersection_area(a, b) * np.maximum(top - bottom, 0.0)
    return _ratio(inter, a[:, 3] * a[:, 4] * a[:, 5], b[:, 3] * b[:, 4] * b[:, 5])


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy rotated NMS: indices (int64) of the kept boxes, highest score first.

    A box is suppressed when its BEV IoU with an already kept box is strictly above
    ``iou_threshold``. Equal scores keep input order (earlier index first).
    """
    b = _as_boxes(boxes, "boxes")
    s = np.asarray(scores, dtype=np.float64)
    if s.shape != (len(b),):
        raise ValueError(f"scores must have shape ({len(b)},) to match boxes, got shape {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("scores contains NaN or infinite values")
    if not np.isfinite(iou_threshold):
        raise ValueError(f"iou_threshold must be finite, got {iou_threshold}")
    order = np.argsort(-s, kind="stable")
    iou = _bev_iou(b[order], b[order])
    keep: list[int] = []
    remaining = np.arange(len(order))
    while remaining.size:
        best, rest = int(remaining[0]), remaining[1:]
        keep.append(best)
        remaining = rest[iou[best, rest] <= iou_threshold]
    return order[np.asarray(keep, dtype=np.intp)].astype(np.int64, copy=False)


def _as_boxes(boxes: np.ndarray, name: str) -> np.ndarray:
    """``boxes`` as a validated float64 ``(N, 7)`` array (a view where possible); errors name the argument."""
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape (N, 7), got {type(boxes).__name__}") from exc
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise ValueError(f"{name} must have shape (N, 7) (x, y, z, l, w, h, yaw), got shape {arr.shape}")
    arr = arr[:, :7]
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    if (arr[:, 3:6] < 0).any():
        raise ValueError(f"{name} has negative sizes (l, w, h must be >= 0)")
    return arr


def _corners(
    x: np.ndarray, y: np.ndarray, length: np.ndarray, width: np.ndarray, cos: np.ndarray, sin: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Corner x and y, each ``(4, P)``, of rectangles given by centre, size and heading cos/sin."""
    ox = _UNIT_CORNERS[:, 0, None] * length
    oy = _UNIT_CORNERS[:, 1, None] * width
    return x + cos * ox - sin * oy, y + sin * ox + cos * oy


def _bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``bev_iou`` on already validated boxes."""
    return _ratio(_intersection_area(a, b), a[:, 3] * a[:, 4], b[:, 3] * b[:, 4])


def _ratio(inter: np.ndarray, size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """Intersection over union from ``(N, M)`` intersections and per-box areas (or volumes)."""
    union = size_a[:, None] + size_b[None, :] - inter
    return np.clip(inter / np.maximum(union, _UNION_FLOOR), 0.0, 1.0)


def _intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, M)`` BEV intersection areas; only circle-prefiltered pairs are clipped, in chunks."""
    out = np.zeros((len(a), len(b)))
    ia, ib = _candidate_pairs(a, b)
    columns_a, columns_b = np.ascontiguousarray(a.T), np.ascontiguousarray(b.T)  # gathers stay contiguous
    for start in range(0, ia.size, _CHUNK_PAIRS):
        pa, pb = ia[start : start + _CHUNK_PAIRS], ib[start : start + _CHUNK_PAIRS]
        out[pa, pb] = _pair_intersection_area(columns_a[:, pa], columns_b[:, pb])
    return out


def _candidate_pairs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs whose circumscribed circles overlap; all other pairs cannot intersect."""
    ra = 0.5 * np.hypot(a[:, 3], a[:, 4])
    rb = 0.5 * np.hypot(b[:, 3], b[:, 4])
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    return np.nonzero(dx * dx + dy * dy < (ra[:, None] + rb[None, :]) ** 2)


def _pair_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(P,)`` intersection areas of pairs of rectangles given as box columns ``a``, ``b`` ``(7, P)``.

    Method: Green's theorem in B's frame. The boundary of A n B is made of the parts of A's edges
    inside B and the parts of B's edges inside A, and the area is half the sum of ``p x q`` over
    these segments ``p -> q``. Each A edge is clipped against B's four edge lines (Liang-Barsky);
    the part of a B edge line inside A runs between the two points where A's boundary crosses it,
    which are the very crossing points found while clipping A's edges, so the boundary pieces meet
    exactly (computing a crossing twice, once per edge, breaks this for nearly parallel edges).
    Chosen over the 24-candidate method (angular sort) and Sutherland-Hodgman (variable vertex
    counts, compaction) because every array keeps the fixed shape ``(4 lines, 4 edges, P)``: no
    sort, no compaction, reductions over short leading axes, and an edge is only intersected with
    a line its endpoints straddle, so parallel edges never need a near-singular solve.

    Robustness: translating by B's centre and rotating by -yaw_B removes large world coordinates
    before any product (like a shift to the mutual centre) and makes B's edge lines exactly
    ``x = +-l/2``, ``y = +-w/2``, so distances to them are exact differences. No inside-test
    epsilon is needed, and one would only add error (measured: ~1e-11 IoU at eps = 1e-12 relative):
    because the crossings are shared, deciding either way for a corner on (or within rounding of)
    a B line only moves a piece of boundary between A's edge and B's edge along that same line.
    Shared or collinear edges thus count once (identical boxes: 1), and touching boxes give pieces
    that cancel (0).
    """
    ax, ay, _, al, aw, _, a_yaw = a
    bx, by, _, bl, bw, _, b_yaw = b
    dx, dy = ax - bx, ay - by
    cos_b, sin_b = np.cos(b_yaw), np.sin(b_yaw)
    cx, cy = cos_b * dx + sin_b * dy, cos_b * dy - sin_b * dx  # A's centre in B's frame
    x, y = _corners(cx, cy, al, aw, np.cos(a_yaw - b_yaw), np.sin(a_yaw - b_yaw))  # A's corners in B's frame

    # B's edge lines in _UNIT_CORNERS edge order: x = l/2, y = w/2, x = -l/2, y = -w/2.
    offset = 0.5 * np.stack([bl, bw, bl, bw])  # distance of each line from B's centre
    extent = 0.5 * np.stack([bw, bl, bw, bl])  # half length of B's edge on it
    dist = offset[:, None] - np.stack([x, y, -x, -y])  # (4 lines, 4 corners, P), positive inside B
    along = np.stack([y, x, y, x])  # corner coordinates along each line
    inside = dist >= 0.0
    in1 = inside[:, _NEXT]
    crosses = inside != in1
    # Where an edge crosses a line, dist != its successor's, so the division is safe; elsewhere t is unused.
    t = np.clip(dist / np.where(crosses, dist - dist[:, _NEXT], 1.0), 0.0, 1.0)

    twice_area = _a_edges_cross(x, y, inside, in1, t) + _b_edges_cross(along, crosses, t, offset, extent)
    return np.clip(0.5 * twice_area, 0.0, np.minimum(al * aw, bl * bw))


def _a_edges_cross(x: np.ndarray, y: np.ndarray, inside: np.ndarray, in1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(P,)`` sum of ``p x q`` over the parts ``p -> q`` of A's edges inside B.

    ``x``, ``y`` ``(4, P)``: A's corners; ``inside``, ``in1`` ``(4 lines, 4 edges, P)``: whether
    each edge's start and end are inside each line; ``t``: where the edge crosses the line. Edge
    ``i`` runs from ``s`` = corner ``i`` to ``e`` = corner ``_NEXT[i]``; clipping keeps the parameter
    interval ``[t_lo, t_hi]``, whose part contributes ``(t_hi - t_lo) (s x e)``.
    """
    t_lo = np.where(inside, 0.0, t).max(axis=0)  # entering a line: t >= crossing
    t_hi = np.where(in1, 1.0, np.where(inside, t, 0.0)).min(axis=0)  # leaving: t <= crossing; both out: empty
    return (np.maximum(t_hi - t_lo, 0.0) * (x * y[_NEXT] - y * x[_NEXT])).sum(axis=0)


def _b_edges_cross(
    along: np.ndarray, crosses: np.ndarray, t: np.ndarray, offset: np.ndarray, extent: np.ndarray
) -> np.ndarray:
    """``(P,)`` sum of ``p x q`` over the parts ``p -> q`` of B's edges inside A.

    A convex A crosses a line at two points, and the line is inside A between them; ``along``
    ``(4 lines, 4 corners, P)`` gives A's corners' coordinates along each line, so the crossing of
    edge ``i`` is at ``along_i + t (along_next - along_i)``. A part of length ``s`` of B's edge at
    distance ``offset`` from B's centre (the origin) contributes ``offset * s`` (counter-clockwise).
    """
    position = along + t * (along[:, _NEXT] - along)
    lo = np.maximum(np.where(crosses, position, np.inf).min(axis=1), -extent)
    hi = np.minimum(np.where(crosses, position, -np.inf).max(axis=1), extent)
    return (offset * np.maximum(hi - lo, 0.0)).sum(axis=0)
