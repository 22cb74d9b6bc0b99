"""Road layouts: lanes, sidewalks, crosswalks, markings and roadside scenery, as plain data.

A :class:`RoadLayout` is what a renderer draws and what the traffic model drives on. Everything is
frozen dataclasses holding numpy arrays in world metres (x east, y north, the junction or the road
centre at the origin):

* **Drivable paths.** :class:`Lane` s are straight centre lines ordered in the driving direction
  (right-hand traffic). At a junction every approach lane ends at its stop line and every exit
  lane starts at the mirrored point of its arm; :class:`Connector` s join them across the junction
  (straight lines, or a straight-arc-straight path for turns). A vehicle route is
  ``approach lane -> connector -> exit lane``.
* **Surfaces.** ``road_polygons`` (arms, the junction box and the corner fillets of the curb
  returns), ``sidewalk_polygons`` (strips along the curbs and quarter annuli at the corners),
  ``crosswalk_polygons`` (one band across each junction arm, or one mid-block band on a straight
  road); ``parking_strips`` lie inside the road surface next to the curbs.
* **Markings** for drawing: ``lane_markings`` (``(K, 2)`` polylines, ``lane_marking_styles``
  says ``"double_solid"`` centre line, ``"dashed"`` lane divider, ``"solid"`` parking edge or
  ``"stop"`` stop line) and ``stop_lines`` with the signal group they belong to.
* **Walking paths.** :class:`Walkway` s: two opposite-direction sub-lanes along every sidewalk
  strip (1.4 m and 2.4 m from the curb), and two across every crosswalk. Sidewalk sub-lanes stop
  1 m short of crosswalk bands, so crossing and strolling pedestrians never share ground.
* **Signals.** ``signal_groups`` names the signal phases, each a conflict-free set of movements:
  at a 4-way intersection ``ns_through`` (north and south approaches, straight and right),
  ``ns_left`` (their protected left turns; opposing left arcs pass 5+ m apart), ``ew_through``,
  ``ew_left``; at a T-junction ``t_through`` (both through directions and the right turn into
  the stem), ``t_left`` (the left turn into the stem) and ``t_stem``; on a straight road with a
  mid-block crosswalk ``vehicles``; always ``pedestrian`` last (all crosswalks at once).
  Connectors (and mid-block lanes, and crosswalk walkways) carry the index of their group;
  junction approach lanes carry -1, since their vehicles follow the group of their connector.
* **Scenery anchors.** ``frontages`` (sidewalk outer edges, for buildings / walls / bushes) and
  ``furniture_lines`` (0.45 m inside the curb, for poles and trees) with the intervals to keep
  clear, plus candidate ``rsu_sites`` at junction corners.

Geometry conventions at a junction: arms ``0..3`` point east, north, west, south (``ARM_NAMES``);
in arm coordinates ``(along, lateral)`` a point is ``along * u + lateral * n`` with ``u`` the arm's
outward direction and ``n`` its left normal. Approach lanes lie at ``lateral > 0``, exit lanes at
``lateral < 0``. Per arm, outward from the junction box: curb return (radius ``corner_radius``),
0.5 m, crosswalk band (``crosswalk_width``), 1.5 m, stop line.

:func:`sample_layout` draws a layout of a given kind from :class:`LayoutParams`;
:func:`sample_scenery` dresses it with static clutter boxes (buildings, walls, poles, trees,
bushes, bus shelters) that return LiDAR points but are not ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "ARM_NAMES",
    "BUILDING",
    "CLUTTER_KIND_NAMES",
    "Connector",
    "LAYOUT_KINDS",
    "Lane",
    "LayoutParams",
    "ParkingStrip",
    "POLE",
    "Polyline",
    "RoadLayout",
    "RoadsideLine",
    "SHELTER",
    "Scenery",
    "SceneryParams",
    "TURNS",
    "VEGETATION",
    "WALL",
    "Walkway",
    "bev_boxes_overlap",
    "build_junction",
    "build_straight",
    "points_in_polygon",
    "points_in_polygons",
    "sample_layout",
    "sample_scenery",
    "turn_path",
]

LAYOUT_KINDS: tuple[str, ...] = ("straight", "intersection", "t_junction")
"""Layout kinds :func:`sample_layout` builds."""

ARM_NAMES: tuple[str, ...] = ("east", "north", "west", "south")
"""Junction arms by index; arm ``a`` points along ``(cos(a pi/2), sin(a pi/2))``."""

TURNS: tuple[str, ...] = ("straight", "left", "right")

CLUTTER_KIND_NAMES: tuple[str, ...] = ("building", "wall", "pole", "vegetation", "shelter")
"""Clutter kinds by code (``Scenery.kinds`` / ``Scenario.clutter_kinds``)."""
BUILDING, WALL, POLE, VEGETATION, SHELTER = range(5)

PED_LANE_OFFSETS: tuple[float, float] = (1.4, 2.4)
"""Distances of the two sidewalk walking sub-lanes from the curb (needs sidewalks >= 3 m)."""
FURNITURE_OFFSET = 0.45
"""Distance of poles and tree trunks from the curb."""
CROSSWALK_SETBACK = 0.5
"""Gap between the end of a curb return and the crosswalk band."""
STOP_LINE_SETBACK = 1.5
"""Gap between the crosswalk band and the stop line."""
CROSSWALK_SUBLANE_OFFSET = 0.6
"""Offset of the two crosswalk walking sub-lanes from the band's centre line."""
PARKING_CLEARANCE = 6.0
"""No parking within this distance beyond a stop line (or either side of a mid-block crosswalk)."""
RIGHT_TURN_CLEARANCE = 1.5
"""Minimum distance of a right-turn path from the curb (half the widest car plus 0.45 m; the
corners of a box on a right turn swing outwards, away from the curb)."""

_ARM_U = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


# -- small geometry helpers --------------------------------------------------------------------
def _frozen(a: Any, dtype: Any = np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype)
    arr.setflags(write=False)
    return arr


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


def _arc(center: np.ndarray, radius: float, theta0: float, sweep: float, step: float = 0.5):
    """Points (and their polar angles) on a circular arc, endpoints included."""
    n = max(2, int(math.ceil(abs(sweep) * radius / step)) + 1)
    th = theta0 + np.linspace(0.0, sweep, n)
    return center + radius * np.stack([np.cos(th), np.sin(th)], axis=-1), th


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """``(P,)`` bool: which points lie inside a simple polygon ``(V, 2)`` (crossing number)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64)[:, :2]
    if len(poly) < 3 or len(p) == 0:
        return np.zeros(len(p), dtype=bool)
    x, y = p[:, 0:1], p[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    straddle = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return np.count_nonzero(straddle & (x < x_cross), axis=1) % 2 == 1


def points_in_polygons(points: np.ndarray, polygons: tuple[np.ndarray, ...] | list[np.ndarray]) -> np.ndarray:
    """``(P,)`` bool: which points lie inside any of ``polygons``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(p), dtype=bool)
    for poly in polygons:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        cand = ~out & np.all((p >= lo) & (p <= hi), axis=1)
        if cand.any():
            out[cand] = points_in_polygon(p[cand], poly)
    return out


def bev_boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0, vertical: bool = False) -> np.ndarray:
    """``(Na, Nb)`` bool: do the BEV rectangles of boxes ``a`` and ``b`` overlap (separating axes)?

    ``margin`` grows every box by that much on each side; ``vertical=True`` also requires the
    z extents to overlap (3D overlap of the upright cuboids). A cheap placement test; rotated IoU
    lives in :mod:`hydra_env.geometry.iou`.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1, 7)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 7)
    out = np.zeros((len(a), len(b)), dtype=bool)
    if len(a) == 0 or len(b) == 0:
        return out
    ca, sa = np.cos(a[:, 6]), np.sin(a[:, 6])
    cb, sb = np.cos(b[:, 6]), np.sin(b[:, 6])
    dx = b[None, :, 0] - a[:, None, 0]
    dy = b[None, :, 1] - a[:, None, 1]
    la, wa = a[:, None, 3] / 2 + margin, a[:, None, 4] / 2 + margin
    lb, wb = b[None, :, 3] / 2 + margin, b[None, :, 4] / 2 + margin
    sep = np.zeros(out.shape, dtype=bool)
    # axes of a: (ca, sa) and (-sa, ca); axes of b likewise
    for ux, uy, owner in ((ca, sa, "a"), (-sa, ca, "a"), (cb, sb, "b"), (-sb, cb, "b")):
        ux = ux[:, None] if owner == "a" else ux[None, :]
        uy = uy[:, None] if owner == "a" else uy[None, :]
        ra = la * np.abs(ca[:, None] * ux + sa[:, None] * uy) + wa * np.abs(-sa[:, None] * ux + ca[:, None] * uy)
        rb = lb * np.abs(cb[None, :] * ux + sb[None, :] * uy) + wb * np.abs(-sb[None, :] * ux + cb[None, :] * uy)
        sep |= np.abs(dx * ux + dy * uy) > ra + rb
    out = ~sep
    if vertical:
        za0, za1 = a[:, None, 2] - a[:, None, 5] / 2, a[:, None, 2] + a[:, None, 5] / 2
        zb0, zb1 = b[None, :, 2] - b[None, :, 5] / 2, b[None, :, 2] + b[None, :, 5] / 2
        out &= (za0 < zb1) & (zb0 < za1)
    return out


# -- data --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Polyline:
    """A path: ``points`` ``(K, 2)``, tangent ``heading`` ``(K,)`` (unwrapped), arclength ``s`` ``(K,)``."""

    points: np.ndarray
    heading: np.ndarray
    s: np.ndarray

    @classmethod
    def from_points(cls, points: Any, heading: Any = None) -> Polyline:
        """Build from vertices; ``heading`` defaults to the direction of each vertex's outgoing segment."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        h = None if heading is None else np.asarray(heading, dtype=np.float64).reshape(-1)
        seg = np.hypot(*np.diff(p, axis=0).T)
        keep = np.concatenate([[True], seg > 1e-9])
        p = p[keep]
        if len(p) < 2:
            raise ValueError(f"a Polyline needs two distinct points; got {len(p)}")
        d = np.diff(p, axis=0)
        if h is None:
            hs = np.arctan2(d[:, 1], d[:, 0])
            h = np.concatenate([hs, hs[-1:]])
        else:
            h = h[keep]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
        return cls(_frozen(p), _frozen(np.unwrap(h)), _frozen(s))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: Any) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``(..., 2)`` and unwrapped headings at arclengths ``s``; straight beyond the ends."""
        s = np.asarray(s, dtype=np.float64)
        sc = np.clip(s, 0.0, self.length)
        h = np.interp(sc, self.s, self.heading)
        ext = s - sc
        x = np.interp(sc, self.s, self.points[:, 0]) + ext * np.cos(h)
        y = np.interp(sc, self.s, self.points[:, 1]) + ext * np.sin(h)
        return np.stack([x, y], axis=-1), h


@dataclass(frozen=True, eq=False)
class Lane:
    """A straight driving lane, ``path`` ordered in the driving direction.

    ``arm``: junction arm (straight road: 0 eastbound, 2 westbound); ``index``: 0 next to the
    centre line; ``inbound``: drives towards the junction (ends at its stop line).
    ``stop_s`` / ``clear_s``: arclength of the stop line and of the end of the signal-controlled
    zone on this lane (NaN when the lane has none; a junction approach lane's zone is its
    connector). ``signal_group``: index into ``RoadLayout.signal_groups`` or -1 (junction approach
    lanes: -1, their vehicles obey the group of the connector they take).
    """

    id: int
    path: Polyline
    arm: int
    index: int
    inbound: bool
    width: float
    stop_s: float = math.nan
    clear_s: float = math.nan
    signal_group: int = -1

    _kinds: ClassVar[dict[str, str]] = {"path": "polyline"}


@dataclass(frozen=True, eq=False)
class Connector:
    """A path across a junction from the end of lane ``from_lane`` to the start of ``to_lane``."""

    id: int
    path: Polyline
    from_lane: int
    to_lane: int
    turn: str
    signal_group: int

    _kinds: ClassVar[dict[str, str]] = {"path": "polyline"}


@dataclass(frozen=True, eq=False)
class Walkway:
    """A pedestrian sub-lane. ``kind`` is ``"sidewalk"`` or ``"crosswalk"``; a crosswalk walkway has
    its curb at ``stop_s`` (where pedestrians wait for their signal) and leaves the road at ``clear_s``."""

    id: int
    path: Polyline
    kind: str
    stop_s: float = math.nan
    clear_s: float = math.nan
    signal_group: int = -1

    _kinds: ClassVar[dict[str, str]] = {"path": "polyline"}


@dataclass(frozen=True, eq=False)
class ParkingStrip:
    """A curbside parking lane: ``path`` runs in the traffic direction, the curb on its right."""

    path: Polyline
    width: float

    _kinds: ClassVar[dict[str, str]] = {"path": "polyline"}


@dataclass(frozen=True, eq=False)
class RoadsideLine:
    """A straight line along a road side for placing scenery: from ``origin`` along ``direction``
    for ``length`` metres, ``outward`` pointing away from the road; ``excluded`` ``(E, 2)`` are
    arclength intervals to keep clear (crosswalks, RSU masts)."""

    origin: np.ndarray
    direction: np.ndarray
    outward: np.ndarray
    length: float
    excluded: np.ndarray

    _kinds: ClassVar[dict[str, str]] = {"origin": "array", "direction": "array", "outward": "array",
                                         "excluded": "array"}

    def point(self, s: Any, offset: Any = 0.0) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        off = np.asarray(offset, dtype=np.float64)
        return self.origin + s[..., None] * self.direction + off[..., None] * self.outward

    def is_excluded(self, s0: float, s1: float) -> bool:
        ex = self.excluded
        return bool(np.any((ex[:, 0] < s1) & (ex[:, 1] > s0))) if len(ex) else False


@dataclass(frozen=True, eq=False)
class RoadLayout:
    """A road layout (see the module docstring). ``half_extent``: radius of the populated scene;
    ``half_length``: how far the roads are drawn (longer, so traffic leaving stays on a road)."""

    kind: str
    half_extent: float
    half_length: float
    lane_width: float
    sidewalk_width: float
    corner_radius: float
    crosswalk_width: float
    lanes: tuple[Lane, ...]
    connectors: tuple[Connector, ...]
    walkways: tuple[Walkway, ...]
    parking_strips: tuple[ParkingStrip, ...]
    road_polygons: tuple[np.ndarray, ...]
    sidewalk_polygons: tuple[np.ndarray, ...]
    crosswalk_polygons: tuple[np.ndarray, ...]
    junction_polygon: np.ndarray
    lane_markings: tuple[np.ndarray, ...]
    lane_marking_styles: tuple[str, ...]
    stop_lines: tuple[np.ndarray, ...]
    stop_line_groups: np.ndarray
    signal_groups: tuple[str, ...]
    rsu_sites: np.ndarray
    frontages: tuple[RoadsideLine, ...]
    furniture_lines: tuple[RoadsideLine, ...]

    @property
    def is_junction(self) -> bool:
        return self.kind != "straight"

    def on_road(self, points: np.ndarray) -> np.ndarray:
        """``(P,)`` bool: points on the road surface (lanes, parking strips, junction)."""
        return points_in_polygons(points, self.road_polygons)

    def on_sidewalk(self, points: np.ndarray) -> np.ndarray:
        return points_in_polygons(points, self.sidewalk_polygons)

    def on_crosswalk(self, points: np.ndarray) -> np.ndarray:
        return points_in_polygons(points, self.crosswalk_polygons)

    # -- serialisation (npz-friendly: plain numeric / unicode arrays, no pickles) ---------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat dict of arrays; :meth:`from_arrays` rebuilds an identical layout."""
        out: dict[str, np.ndarray] = {"kind": np.array(self.kind)}
        for name in ("half_extent", "half_length", "lane_width", "sidewalk_width", "corner_radius",
                     "crosswalk_width"):
            out[name] = np.array(getattr(self, name), dtype=np.float64)
        for name, cls in (("lanes", Lane), ("connectors", Connector), ("walkways", Walkway),
                          ("parking_strips", ParkingStrip), ("frontages", RoadsideLine),
                          ("furniture_lines", RoadsideLine)):
            out.update(_pack_records(name, getattr(self, name), cls))
        for name in ("road_polygons", "sidewalk_polygons", "crosswalk_polygons", "lane_markings", "stop_lines"):
            out.update(_pack_ragged(name, getattr(self, name)))
        out["junction_polygon"] = np.asarray(self.junction_polygon, dtype=np.float64)
        out["lane_marking_styles"] = _str_array(self.lane_marking_styles)
        out["stop_line_groups"] = np.asarray(self.stop_line_groups, dtype=np.int64)
        out["signal_groups"] = _str_array(self.signal_groups)
        out["rsu_sites"] = np.asarray(self.rsu_sites, dtype=np.float64)
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> RoadLayout:
        a = arrays
        kw: dict[str, Any] = {"kind": str(a["kind"])}
        for name in ("half_extent", "half_length", "lane_width", "sidewalk_width", "corner_radius",
                     "crosswalk_width"):
            kw[name] = float(a[name])
        for name, rcls in (("lanes", Lane), ("connectors", Connector), ("walkways", Walkway),
                           ("parking_strips", ParkingStrip), ("frontages", RoadsideLine),
                           ("furniture_lines", RoadsideLine)):
            kw[name] = _unpack_records(name, a, rcls)
        for name in ("road_polygons", "sidewalk_polygons", "crosswalk_polygons", "lane_markings", "stop_lines"):
            kw[name] = _unpack_ragged(name, a)
        kw["junction_polygon"] = _frozen(a["junction_polygon"])
        kw["lane_marking_styles"] = tuple(str(s) for s in a["lane_marking_styles"])
        kw["stop_line_groups"] = _frozen(a["stop_line_groups"], np.int64)
        kw["signal_groups"] = tuple(str(s) for s in a["signal_groups"])
        kw["rsu_sites"] = _frozen(a["rsu_sites"]).reshape(-1, 3)
        return cls(**kw)


def _str_array(items: tuple[str, ...]) -> np.ndarray:
    return np.array(list(items), dtype=str) if items else np.zeros(0, dtype="<U1")


def _pack_ragged(prefix: str, arrays: Any) -> dict[str, np.ndarray]:
    arrs = [np.asarray(x, dtype=np.float64) for x in arrays]
    width = arrs[0].shape[1] if arrs and arrs[0].ndim == 2 else 2
    data = np.concatenate([x.reshape(-1, width) for x in arrs]) if arrs else np.zeros((0, width))
    return {f"{prefix}.data": data, f"{prefix}.sizes": np.array([len(x) for x in arrs], dtype=np.int64)}


def _unpack_ragged(prefix: str, a: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    data, sizes = a[f"{prefix}.data"], a[f"{prefix}.sizes"]
    cuts = np.concatenate([[0], np.cumsum(sizes)])
    return tuple(_frozen(data[cuts[i]:cuts[i + 1]]) for i in range(len(sizes)))


def _pack_records(prefix: str, records: tuple[Any, ...], cls: type) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for f in fields(cls):
        vals = [getattr(r, f.name) for r in records]
        kind = cls._kinds.get(f.name, "scalar")
        key = f"{prefix}.{f.name}"
        if kind == "polyline":
            out.update(_pack_ragged(key, [np.column_stack([p.points, p.heading]) for p in vals]))
        elif kind == "array":
            out.update(_pack_ragged(key, [np.asarray(v, dtype=np.float64).reshape(-1, 2) for v in vals]))
        elif f.type in ("str", str):
            out[key] = _str_array(tuple(vals))
        elif f.type in ("int", "bool", int, bool):
            out[key] = np.array(vals, dtype=np.int64)
        else:
            out[key] = np.array(vals, dtype=np.float64)
    out[f"{prefix}.count"] = np.array(len(records), dtype=np.int64)
    return out


def _unpack_records(prefix: str, a: dict[str, np.ndarray], cls: type) -> tuple[Any, ...]:
    n = int(a[f"{prefix}.count"])
    cols: dict[str, list[Any]] = {}
    for f in fields(cls):
        kind = cls._kinds.get(f.name, "scalar")
        key = f"{prefix}.{f.name}"
        if kind == "polyline":
            cols[f.name] = [Polyline.from_points(x[:, :2], x[:, 2]) for x in _unpack_ragged(key, a)]
        elif kind == "array":
            parts = _unpack_ragged(key, a)
            cols[f.name] = [p if f.name == "excluded" else _frozen(p.reshape(-1)) for p in parts]
        elif f.type in ("str", str):
            cols[f.name] = [str(v) for v in a[key]]
        elif f.type in ("bool", bool):
            cols[f.name] = [bool(v) for v in a[key]]
        elif f.type in ("int", int):
            cols[f.name] = [int(v) for v in a[key]]
        else:
            cols[f.name] = [float(v) for v in a[key]]
    return tuple(cls(**{k: cols[k][i] for k in cols}) for i in range(n))


# -- paths -------------------------------------------------------------------------------------
def _turn_corner(entry: np.ndarray, h_in: np.ndarray, exit_: np.ndarray, h_out: np.ndarray):
    """Corner point where the entry and exit lines meet, distances to it, signed turn angle."""
    t = np.linalg.solve(np.column_stack([h_in, h_out]), exit_ - entry)
    corner = entry + t[0] * h_in
    phi = math.atan2(h_in[0] * h_out[1] - h_in[1] * h_out[0], float(h_in @ h_out))
    return corner, float(t[0]), float(t[1]), phi


def turn_path(entry: Any, h_in: Any, exit_: Any, h_out: Any, radius: float, step: float = 0.5) -> Polyline:
    """Path from ``entry`` (heading vector ``h_in``) to ``exit_`` (heading ``h_out``): a straight line
    when the headings agree, else straight - circular arc of ``radius`` - straight (a fillet)."""
    e, x = np.asarray(entry, dtype=np.float64), np.asarray(exit_, dtype=np.float64)
    hi = np.asarray(h_in, dtype=np.float64) / np.linalg.norm(h_in)
    ho = np.asarray(h_out, dtype=np.float64) / np.linalg.norm(h_out)
    h0 = math.atan2(hi[1], hi[0])
    if abs(hi[0] * ho[1] - hi[1] * ho[0]) < 1e-9:
        return Polyline.from_points([e, x], [h0, h0])
    corner, t_in, t_out, phi = _turn_corner(e, hi, x, ho)
    tangent = radius * math.tan(abs(phi) / 2)
    if tangent > t_in + 1e-6 or tangent > t_out + 1e-6:
        raise ValueError(f"turn radius {radius:.2f} does not fit between entry and exit")
    t1 = corner - tangent * hi
    centre = t1 + radius * _rot90(hi) * (1.0 if phi > 0 else -1.0)
    theta0 = math.atan2(t1[1] - centre[1], t1[0] - centre[0])
    arc, _ = _arc(centre, radius, theta0, phi, step)
    heads = h0 + np.linspace(0.0, phi, len(arc))
    pts = np.concatenate([e[None], arc, x[None]])
    return Polyline.from_points(pts, np.concatenate([[h0], heads, [h0 + phi]]))


# -- builders ----------------------------------------------------------------------------------
def _rect(u: np.ndarray, n: np.ndarray, a0: float, a1: float, l0: float, l1: float) -> np.ndarray:
    """Polygon ``{a u + l n : a in [a0, a1], l in [l0, l1]}``."""
    return _frozen([a0 * u + l0 * n, a1 * u + l0 * n, a1 * u + l1 * n, a0 * u + l1 * n])


def _line(u: np.ndarray, n: np.ndarray, a0: float, a1: float, lat: float) -> np.ndarray:
    return _frozen([a0 * u + lat * n, a1 * u + lat * n])


def _split_interval(lo: float, hi: float, holes: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """``[lo, hi]`` minus the ``holes``, as sorted sub-intervals longer than 1 m."""
    parts = [(lo, hi)]
    for h0, h1 in holes:
        nxt = []
        for p0, p1 in parts:
            if h1 <= p0 or h0 >= p1:
                nxt.append((p0, p1))
                continue
            if h0 > p0:
                nxt.append((p0, h0))
            if h1 < p1:
                nxt.append((h1, p1))
        parts = nxt
    return [(a, b) for a, b in parts if b - a > 1.0]


class _Builder:
    """Accumulates the parts of a layout."""

    def __init__(self) -> None:
        self.lanes: list[Lane] = []
        self.connectors: list[Connector] = []
        self.walkways: list[Walkway] = []
        self.parking: list[ParkingStrip] = []
        self.road: list[np.ndarray] = []
        self.sidewalk: list[np.ndarray] = []
        self.crosswalk: list[np.ndarray] = []
        self.markings: list[np.ndarray] = []
        self.styles: list[str] = []
        self.stop_lines: list[np.ndarray] = []
        self.stop_groups: list[int] = []
        self.frontages: list[RoadsideLine] = []
        self.furniture: list[RoadsideLine] = []

    def lane(self, pts: np.ndarray, **kw: Any) -> int:
        self.lanes.append(Lane(id=len(self.lanes), path=Polyline.from_points(pts), **kw))
        return len(self.lanes) - 1

    def walkway(self, start: np.ndarray, end: np.ndarray, kind: str, **kw: Any) -> None:
        self.walkways.append(Walkway(id=len(self.walkways), path=Polyline.from_points([start, end]), kind=kind, **kw))

    def mark(self, pts: np.ndarray, style: str) -> None:
        self.markings.append(_frozen(pts))
        self.styles.append(style)

    def roadside(self, target: list[RoadsideLine], a: np.ndarray, b: np.ndarray, outward: np.ndarray,
                 excluded: list[tuple[float, float]]) -> None:
        """Line from point ``a`` to ``b``; ``excluded`` intervals in arclength from ``a``."""
        length = float(np.linalg.norm(b - a))
        if length < 1.0:
            return
        ex = np.array(excluded, dtype=np.float64).reshape(-1, 2)
        target.append(RoadsideLine(_frozen(a), _frozen((b - a) / length), _frozen(outward), length, _frozen(ex)))

    def finish(self, kind: str, params: dict[str, float], junction: np.ndarray, groups: tuple[str, ...],
               rsu_sites: np.ndarray) -> RoadLayout:
        return RoadLayout(
            kind=kind,
            lanes=tuple(self.lanes),
            connectors=tuple(self.connectors),
            walkways=tuple(self.walkways),
            parking_strips=tuple(self.parking),
            road_polygons=tuple(self.road),
            sidewalk_polygons=tuple(self.sidewalk),
            crosswalk_polygons=tuple(self.crosswalk),
            junction_polygon=_frozen(junction).reshape(-1, 2),
            lane_markings=tuple(self.markings),
            lane_marking_styles=tuple(self.styles),
            stop_lines=tuple(self.stop_lines),
            stop_line_groups=_frozen(self.stop_groups, np.int64),
            signal_groups=groups,
            rsu_sites=_frozen(rsu_sites).reshape(-1, 3),
            frontages=tuple(self.frontages),
            furniture_lines=tuple(self.furniture),
            **params,
        )


def build_straight(
    *,
    lanes_per_direction: int,
    half_extent: float,
    half_length: float,
    lane_width: float = 3.5,
    sidewalk_width: float = 3.5,
    parking: bool = False,
    parking_width: float = 2.5,
    crosswalk_x: float | None = None,
    crosswalk_width: float = 3.0,
) -> RoadLayout:
    """A straight two-way road along x from ``-half_length`` to ``half_length``, optionally with a
    signalised mid-block crosswalk centred at ``x = crosswalk_x`` (groups ``vehicles`` / ``pedestrian``)."""
    n, lw, sw, cw, pw = int(lanes_per_direction), lane_width, sidewalk_width, crosswalk_width, parking_width
    L, E = half_length, half_extent
    half_w = n * lw + (pw if parking else 0.0)
    b = _Builder()
    ex, ey = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    has_cw = crosswalk_x is not None
    xc = float(crosswalk_x) if has_cw else 0.0
    c0, c1 = xc - cw / 2, xc + cw / 2
    groups = ("vehicles", "pedestrian") if has_cw else ()
    for k in range(n):
        y = (k + 0.5) * lw
        east = dict(stop_s=c0 - STOP_LINE_SETBACK + L, clear_s=c1 + STOP_LINE_SETBACK + L, signal_group=0)
        west = dict(stop_s=L - c1 - STOP_LINE_SETBACK, clear_s=L - c0 + STOP_LINE_SETBACK, signal_group=0)
        b.lane(np.array([[-L, -y], [L, -y]]), arm=0, index=k, inbound=False, width=lw, **(east if has_cw else {}))
        b.lane(np.array([[L, y], [-L, y]]), arm=2, index=k, inbound=False, width=lw, **(west if has_cw else {}))
    b.road.append(_rect(ex, ey, -L, L, -half_w, half_w))
    holes = [(c0 - STOP_LINE_SETBACK, c1 + STOP_LINE_SETBACK)] if has_cw else []
    for a0, a1 in _split_interval(-L, L, holes):
        b.mark(_line(ex, ey, a0, a1, 0.0), "double_solid")
        for k in range(1, n):
            b.mark(_line(ex, ey, a0, a1, k * lw), "dashed")
            b.mark(_line(ex, ey, a0, a1, -k * lw), "dashed")
        if parking:
            b.mark(_line(ex, ey, a0, a1, n * lw), "solid")
            b.mark(_line(ex, ey, a0, a1, -n * lw), "solid")
    if has_cw:
        b.crosswalk.append(_rect(ex, ey, c0, c1, -half_w, half_w))
        east_stop = np.array([[c0 - STOP_LINE_SETBACK, 0.0], [c0 - STOP_LINE_SETBACK, -n * lw]])
        west_stop = np.array([[c1 + STOP_LINE_SETBACK, 0.0], [c1 + STOP_LINE_SETBACK, n * lw]])
        for stop_pts in (east_stop, west_stop):
            b.stop_lines.append(_frozen(stop_pts))
            b.stop_groups.append(0)
            b.mark(stop_pts, "stop")
        reach = half_w + sw - 0.5
        for sign in (-1.0, 1.0):  # two sub-lanes, opposite directions
            x = xc + sign * CROSSWALK_SUBLANE_OFFSET
            start, end = np.array([x, -sign * reach]), np.array([x, sign * reach])
            b.walkway(start, end, "crosswalk", stop_s=sw - 0.5, clear_s=sw - 0.5 + 2 * half_w, signal_group=1)
    for side in (-1.0, 1.0):  # south, north
        curb = side * half_w
        sw_holes = [(c0 - 1.0, c1 + 1.0)] if has_cw else []
        b.sidewalk.append(_rect(ex, ey, -L, L, curb, curb + side * sw))
        for a0, a1 in _split_interval(-L, L, sw_holes):
            for j, off in enumerate(PED_LANE_OFFSETS):
                y = curb + side * off
                pa, pb = np.array([a0, y]), np.array([a1, y])
                b.walkway(*((pa, pb) if j == 0 else (pb, pa)), "sidewalk")  # sub-lanes walk opposite ways
        if parking:
            y = side * (n * lw + pw / 2)
            clear = PARKING_CLEARANCE + STOP_LINE_SETBACK
            park_holes = [(c0 - clear, c1 + clear)] if has_cw else []
            for a0, a1 in _split_interval(-E, E, park_holes):
                pts = np.array([[a0, y], [a1, y]]) if side < 0 else np.array([[a1, y], [a0, y]])
                b.parking.append(ParkingStrip(Polyline.from_points(pts), pw))
        outward = np.array([0.0, side])
        excl = [(c0 - 1.5 + E, c1 + 1.5 + E)] if has_cw else []
        b.roadside(b.frontages, np.array([-E, curb + side * sw]), np.array([E, curb + side * sw]), outward, [])
        b.roadside(b.furniture, np.array([-E, curb + side * FURNITURE_OFFSET]),
                   np.array([E, curb + side * FURNITURE_OFFSET]), outward, excl)
    params = dict(half_extent=E, half_length=L, lane_width=lw, sidewalk_width=sw, corner_radius=math.nan,
                  crosswalk_width=cw)
    return b.finish("straight", params, np.zeros((0, 2)), groups, np.zeros((0, 3)))


def build_junction(
    *,
    lanes_ew: int,
    lanes_ns: int,
    half_extent: float,
    half_length: float,
    lane_width: float = 3.5,
    sidewalk_width: float = 3.5,
    corner_radius: float = 6.0,
    crosswalk_width: float = 3.0,
    parking_ew: bool = False,
    parking_ns: bool = False,
    parking_width: float = 2.5,
    missing_arm: int | None = None,
) -> RoadLayout:
    """A signalised 4-way intersection of an east-west and a north-south road (``lanes_*`` lanes per
    direction), or a T-junction when ``missing_arm`` (0..3) is given; the stem of a T is the arm
    opposite the missing one and may not have more lanes than the through road."""
    lw, sw, rc, cw, pw = lane_width, sidewalk_width, corner_radius, crosswalk_width, parking_width
    L, E = half_length, half_extent
    if rc <= sw:
        raise ValueError(f"corner_radius ({rc}) must exceed sidewalk_width ({sw})")
    n_axis = (int(lanes_ew), int(lanes_ns))
    w_axis = (n_axis[0] * lw + (pw if parking_ew else 0.0), n_axis[1] * lw + (pw if parking_ns else 0.0))
    park_axis = (parking_ew, parking_ns)
    present = tuple(a != missing_arm for a in range(4))
    if missing_arm is not None and n_axis[missing_arm % 2] > n_axis[(missing_arm + 1) % 2]:
        raise ValueError("a T-junction's stem may not have more lanes than its through road")
    arms = [a for a in range(4) if present[a]]
    U = [_ARM_U[a] for a in range(4)]
    N = [_rot90(_ARM_U[a]) for a in range(4)]
    n = [n_axis[a % 2] for a in range(4)]
    W = [w_axis[a % 2] for a in range(4)]  # half width of arm a's road
    D = [w_axis[(a + 1) % 2] for a in range(4)]  # distance from the centre to the box edge along arm a
    b0 = [D[a] + rc + CROSSWALK_SETBACK for a in range(4)]
    b1 = [b0[a] + cw for a in range(4)]
    bs = [b1[a] + STOP_LINE_SETBACK for a in range(4)]
    # signal phases (conflict-free sets of movements); a connector's signal group is its phase
    if missing_arm is None:
        groups = ("ns_through", "ns_left", "ew_through", "ew_left", "pedestrian")
    else:
        groups = ("t_through", "t_left", "t_stem", "pedestrian")
        stem, left_arm = (missing_arm + 2) % 4, (missing_arm + 3) % 4

    def phase(a: int, turn: str) -> int:
        if missing_arm is None:
            axis = "ew" if a % 2 == 0 else "ns"
            return groups.index(f"{axis}_left" if turn == "left" else f"{axis}_through")
        if a == stem:
            return groups.index("t_stem")
        return groups.index("t_left" if (a == left_arm and turn == "left") else "t_through")

    ped_group = groups.index("pedestrian")

    def P(a: int, along: float, lat: float) -> np.ndarray:
        return along * U[a] + lat * N[a]

    bld = _Builder()
    # lanes
    in_lane: dict[tuple[int, int], int] = {}
    out_lane: dict[tuple[int, int], int] = {}
    for a in arms:
        for k in range(n[a]):
            lat = (k + 0.5) * lw
            in_lane[a, k] = bld.lane(np.array([P(a, L, lat), P(a, bs[a], lat)]), arm=a, index=k, inbound=True,
                                     width=lw, stop_s=L - bs[a])
            out_lane[a, k] = bld.lane(np.array([P(a, bs[a], -lat), P(a, L, -lat)]), arm=a, index=k,
                                      inbound=False, width=lw)

    # corners: P0 box corner, C curb-return centre (corner c between arms c and c+1)
    corner_ok = [present[c] and present[(c + 1) % 4] for c in range(4)]
    corner_p0 = [D[c] * U[c] + W[c] * N[c] for c in range(4)]
    corner_c = [corner_p0[c] + rc * (U[c] + U[(c + 1) % 4]) for c in range(4)]

    def curb_points(c: int) -> np.ndarray:
        """Dense points on the curb around corner c (straight curbs, then the return arc)."""
        a1, a2 = (c + 1) % 4, c
        s = np.arange(0.0, 30.0, 0.25)
        line1 = (D[c] + rc + s)[:, None] * U[c] + W[c] * N[c]
        line2 = (D[a1] + rc + s)[:, None] * U[a1] - W[a1] * N[a1]
        start = corner_p0[c] + rc * U[a2] - corner_c[c]
        arc, _ = _arc(corner_c[c], rc, math.atan2(start[1], start[0]), -math.pi / 2, 0.25)
        return np.concatenate([line1, arc, line2])

    # connectors
    def movements(a: int, k: int) -> list[tuple[str, int, int]]:
        """(turn, exit arm, exit lane) available from approach lane k of arm a."""
        straight, left, right = (a + 2) % 4, (a + 3) % 4, (a + 1) % 4
        out: list[tuple[str, int, int]] = []
        if present[straight]:
            out.append(("straight", straight, k))
            if k == 0 and present[left]:
                out.append(("left", left, 0))
            if k == n[a] - 1 and present[right]:
                out.append(("right", right, n[right] - 1))
        else:  # stem of a T: split the lanes between left and right turns
            n_left = (n[a] + 1) // 2
            if n[a] == 1 or k < n_left:
                out.append(("left", left, k))
            if n[a] == 1 or k >= n_left:
                out.append(("right", right, n[right] - n[a] + k))
        return out

    def entry_exit(a: int, k: int, b_: int, kk: int):
        return P(a, bs[a], (k + 0.5) * lw), -U[a], P(b_, bs[b_], -(kk + 0.5) * lw), U[b_]

    def base_radius(a: int, turn: str) -> float:
        """Radius for the innermost turning lane of approach a (others nest concentrically)."""
        k = 0 if turn == "left" else n[a] - 1
        mv = [m for m in movements(a, k) if m[0] == turn]
        if not mv:  # the stem's inner right lane is its last lane
            return math.nan
        _, b_, kk = mv[0]
        e, hi, x, ho = entry_exit(a, k, b_, kk)
        _, t_in, t_out, _ = _turn_corner(e, hi, x, ho)
        r_max = min(t_in, t_out) - 0.3
        if turn == "left":
            return r_max
        curb = curb_points(a)  # right turns from arm a hug corner a
        best_r, best_clear = r_max, -math.inf
        for r in np.arange(r_max, 3.0, -0.25):
            pts = turn_path(e, hi, x, ho, float(r), step=1.0).points
            clear = float(np.sqrt(((pts[:, None, :] - curb[None]) ** 2).sum(-1)).min())
            if clear >= RIGHT_TURN_CLEARANCE:
                return float(r)
            if clear > best_clear:
                best_r, best_clear = float(r), clear
        return best_r

    for a in arms:
        radii = {t: base_radius(a, t) for t in ("left", "right")}
        for k in range(n[a]):
            for turn, b_, kk in movements(a, k):
                e, hi, x, ho = entry_exit(a, k, b_, kk)
                if turn == "straight":
                    r = 0.0
                elif turn == "left":
                    r = radii["left"] + k * lw
                else:
                    r = radii["right"] + (n[a] - 1 - k) * lw
                bld.connectors.append(Connector(id=len(bld.connectors), path=turn_path(e, hi, x, ho, r),
                                                from_lane=in_lane[a, k], to_lane=out_lane[b_, kk], turn=turn,
                                                signal_group=phase(a, turn)))

    # surfaces
    wns, wew = w_axis[1], w_axis[0]
    box = _frozen([[-wns, -wew], [wns, -wew], [wns, wew], [-wns, wew]])
    bld.road.append(box)
    for a in arms:
        bld.road.append(_rect(U[a], N[a], D[a], L, -W[a], W[a]))
        bld.crosswalk.append(_rect(U[a], N[a], b0[a], b1[a], -W[a], W[a]))
    rsu: list[list[float]] = []
    for c in range(4):
        if not corner_ok[c]:
            continue
        p0, cc = corner_p0[c], corner_c[c]
        start = p0 + rc * U[c] - cc
        outer, th = _arc(cc, rc, math.atan2(start[1], start[0]), -math.pi / 2)
        inner = cc + (rc - sw) * np.stack([np.cos(th), np.sin(th)], axis=-1)
        bld.road.append(_frozen(np.concatenate([p0[None], outer])))
        bld.sidewalk.append(_frozen(np.concatenate([outer, inner[::-1]])))
        d = (p0 - cc) / np.linalg.norm(p0 - cc)
        site = cc + (rc - 0.6) * d
        rsu.append([site[0], site[1], math.atan2(-site[1], -site[0])])
    junction = box  # the fillets of the curb returns are separate road polygons

    # per-arm sidewalks, walkways, scenery lines, parking, markings
    for a in arms:
        for side in (1.0, -1.0):
            c = a if side > 0 else (a + 3) % 4
            if not corner_ok[c]:
                continue  # faces the missing arm of a T: the through strip below covers it
            u, nn = U[a], N[a] * side
            a_lo = D[a] + rc
            bld.sidewalk.append(_rect(u, nn, a_lo, L, W[a], W[a] + sw))
            for j, off in enumerate(PED_LANE_OFFSETS):
                p_in, p_out = (b1[a] + 1.0) * u + (W[a] + off) * nn, L * u + (W[a] + off) * nn
                bld.walkway(*((p_in, p_out) if j == 0 else (p_out, p_in)), "sidewalk")  # outward, inward
            bld.roadside(bld.frontages, a_lo * u + (W[a] + sw) * nn, E * u + (W[a] + sw) * nn, nn, [])
            f0 = a_lo + 0.5
            bld.roadside(bld.furniture, f0 * u + (W[a] + FURNITURE_OFFSET) * nn, E * u + (W[a] + FURNITURE_OFFSET) * nn,
                         nn, [(b0[a] - 1.5 - f0, b1[a] + 1.5 - f0)])
    if missing_arm is not None:
        m = missing_arm
        ut, um = U[(m + 3) % 4], U[m]  # along the through road (towards arm m-1), towards the missing arm
        curb = D[m]
        bld.sidewalk.append(_rect(ut, um, -L, L, curb, curb + sw))
        band_e = (b0[(m + 3) % 4], b1[(m + 3) % 4])  # crosswalk of arm m-1 along +ut
        band_w = (-b1[(m + 1) % 4], -b0[(m + 1) % 4])  # crosswalk of arm m+1 along -ut
        for a0, a1 in _split_interval(-L, L, [(band_w[0] - 1.0, band_w[1] + 1.0), (band_e[0] - 1.0, band_e[1] + 1.0)]):
            for j, off in enumerate(PED_LANE_OFFSETS):
                pa, pb = a0 * ut + (curb + off) * um, a1 * ut + (curb + off) * um
                bld.walkway(*((pa, pb) if j == 0 else (pb, pa)), "sidewalk")
        bld.roadside(bld.frontages, -E * ut + (curb + sw) * um, E * ut + (curb + sw) * um, um, [])
        excl = [(band_w[0] - 1.5 + E, band_w[1] + 1.5 + E), (band_e[0] - 1.5 + E, band_e[1] + 1.5 + E),
                (E - 2.0, E + 2.0)]  # both crosswalks and the RSU site opposite the stem
        bld.roadside(bld.furniture, -E * ut + (curb + FURNITURE_OFFSET) * um, E * ut + (curb + FURNITURE_OFFSET) * um,
                     um, excl)
        site = (curb + 0.6) * um
        rsu.append([site[0], site[1], math.atan2(-um[1], -um[0])])

    for a in arms:
        u, nn = U[a], N[a]
        # crosswalk walkways: two sub-lanes at the band centre +- 0.6 m, opposite directions
        mid, reach = (b0[a] + b1[a]) / 2, W[a] + sw - 0.5
        for sign in (-1.0, 1.0):
            along = mid + sign * CROSSWALK_SUBLANE_OFFSET
            bld.walkway(P(a, along, -sign * reach), P(a, along, sign * reach), "crosswalk", stop_s=sw - 0.5,
                        clear_s=sw - 0.5 + 2 * W[a], signal_group=ped_group)
        if park_axis[a % 2]:
            lat = n[a] * lw + pw / 2
            a_lo, a_hi = bs[a] + PARKING_CLEARANCE, E
            if a_hi - a_lo > 5.0:
                bld.parking.append(ParkingStrip(Polyline.from_points([P(a, a_hi, lat), P(a, a_lo, lat)]), pw))
                bld.parking.append(ParkingStrip(Polyline.from_points([P(a, a_lo, -lat), P(a, a_hi, -lat)]), pw))
            bld.mark(_line(u, nn, bs[a], L, n[a] * lw), "solid")
            bld.mark(_line(u, nn, bs[a], L, -n[a] * lw), "solid")
        bld.mark(_line(u, nn, bs[a], L, 0.0), "double_solid")
        for k in range(1, n[a]):
            bld.mark(_line(u, nn, bs[a], L, k * lw), "dashed")
            bld.mark(_line(u, nn, bs[a], L, -k * lw), "dashed")
        stop = _frozen([P(a, bs[a], 0.0), P(a, bs[a], n[a] * lw)])
        bld.stop_lines.append(stop)
        bld.stop_groups.append(phase(a, movements(a, 0)[0][0]))  # the arm's main movement
        bld.mark(stop, "stop")

    params = dict(half_extent=E, half_length=L, lane_width=lw, sidewalk_width=sw, corner_radius=rc,
                  crosswalk_width=cw)
    kind = "intersection" if missing_arm is None else "t_junction"
    return bld.finish(kind, params, junction, groups, np.array(rsu, dtype=np.float64))


# -- sampling ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class LayoutParams:
    """Ranges :func:`sample_layout` draws from (metres; ``(lo, hi)`` pairs are uniform ranges)."""

    lanes_per_direction: tuple[int, int] = (1, 3)
    lane_width: float = 3.5
    sidewalk_width: tuple[float, float] = (3.0, 4.0)
    corner_radius: tuple[float, float] = (5.0, 8.0)
    crosswalk_width: tuple[float, float] = (3.0, 4.0)
    parking_width: float = 2.5
    parking_prob: float = 0.6
    midblock_crosswalk_prob: float = 0.6
    half_extent: float = 100.0
    half_length: float = 160.0


def sample_layout(kind: str, rng: np.random.Generator, params: LayoutParams) -> RoadLayout:
    """Draw a layout of ``kind`` (one of ``LAYOUT_KINDS``)."""
    if kind not in LAYOUT_KINDS:
        raise ValueError(f"layout kind must be one of {LAYOUT_KINDS}; got {kind!r}")
    lo, hi = params.lanes_per_direction
    sw = float(rng.uniform(*params.sidewalk_width))
    cw = float(rng.uniform(*params.crosswalk_width))
    common = dict(half_extent=params.half_extent, half_length=params.half_length, lane_width=params.lane_width,
                  sidewalk_width=sw, crosswalk_width=cw, parking_width=params.parking_width)
    if kind == "straight":
        n = int(rng.integers(lo, hi + 1))
        parking = bool(rng.random() < params.parking_prob)
        xc = float(rng.uniform(-25.0, 25.0)) if rng.random() < params.midblock_crosswalk_prob else None
        return build_straight(lanes_per_direction=n, parking=parking, crosswalk_x=xc, **common)
    n_ew, n_ns = (int(v) for v in rng.integers(lo, hi + 1, size=2))
    rc = float(rng.uniform(*params.corner_radius))
    rc = max(rc, sw + 1.0)
    park_ew, park_ns = (bool(v) for v in rng.random(2) < params.parking_prob)
    missing = None
    if kind == "t_junction":
        missing = int(rng.integers(0, 4))
        stem_is_ew = missing % 2 == 0
        if (n_ew > n_ns) if stem_is_ew else (n_ns > n_ew):  # the stem never has more lanes
            n_ew, n_ns = n_ns, n_ew
    return build_junction(lanes_ew=n_ew, lanes_ns=n_ns, corner_radius=rc, parking_ew=park_ew, parking_ns=park_ns,
                          missing_arm=missing, **common)


# -- scenery -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneryParams:
    """Densities of the roadside clutter :func:`sample_scenery` places."""

    building_prob: float = 0.7
    """Per frontage slot: a building (else a wall with ``wall_prob``, else a gap)."""
    wall_prob: float = 0.12
    pole_spacing: float = 40.0
    """Mean distance between poles along each furniture line."""
    tree_density: float = 0.8
    """Street trees (trunk + elevated canopy) per 100 m of furniture line."""
    bush_density: float = 1.0
    """Vegetation clusters per 100 m of frontage."""
    shelter_prob: float = 0.15
    """Probability of a bus shelter per frontage."""


@dataclass(frozen=True, eq=False)
class Scenery:
    """Static clutter: boxes ``(C, 7)``, kinds ``(C,)`` (codes into ``CLUTTER_KIND_NAMES``), reflectivity ``(C,)``."""

    boxes: np.ndarray
    kinds: np.ndarray
    reflectivity: np.ndarray


_REFLECTIVITY_RANGES = {BUILDING: (0.3, 0.6), WALL: (0.25, 0.5), POLE: (0.5, 0.75), VEGETATION: (0.05, 0.2),
                        SHELTER: (0.4, 0.7)}


def sample_scenery(
    layout: RoadLayout,
    rng: np.random.Generator,
    params: SceneryParams,
    fixed_boxes: np.ndarray | None = None,
    fixed_kinds: np.ndarray | None = None,
) -> Scenery:
    """Dress ``layout`` with clutter. ``fixed_boxes`` (e.g. RSU masts) are kept first and avoided.

    Buildings, walls, bushes and shelters stand behind the sidewalks and never touch a road,
    sidewalk or crosswalk polygon; poles and tree trunks stand in the furniture strip next to the
    curb (clear of crosswalks); tree canopies start 4.2 m above ground, above the tallest truck.
    No two clutter boxes intersect in 3D except the parts of one vegetation cluster.
    """
    boxes: list[np.ndarray] = []
    kinds: list[int] = []
    cluster: list[int] = []  # vegetation cluster id (-1: none); members may touch each other
    if fixed_boxes is not None and len(fixed_boxes):
        fixed = np.asarray(fixed_boxes, dtype=np.float64).reshape(-1, 7)
        for bx, kd in zip(fixed, np.asarray(fixed_kinds), strict=True):
            boxes.append(bx)
            kinds.append(int(kd))
            cluster.append(-1)
    keepout = layout.road_polygons + layout.sidewalk_polygons + layout.crosswalk_polygons
    next_cluster = [0]

    def try_add(box: np.ndarray, kind: int, check_keepout: bool, cluster_id: int = -1) -> bool:
        if check_keepout:
            c, s = math.cos(box[6]), math.sin(box[6])
            hl, hw = box[3] / 2, box[4] / 2
            loc = np.array([[hl, hw], [hl, -hw], [-hl, hw], [-hl, -hw], [hl, 0], [-hl, 0], [0, hw], [0, -hw], [0, 0]])
            pts = box[:2] + loc @ np.array([[c, s], [-s, c]])
            if points_in_polygons(pts, keepout).any():
                return False
        if boxes:
            hit = bev_boxes_overlap(box[None], np.array(boxes), margin=0.05, vertical=True)[0]
            if cluster_id >= 0:
                hit &= np.array(cluster) != cluster_id
            if hit.any():
                return False
        boxes.append(box)
        kinds.append(kind)
        cluster.append(cluster_id)
        return True

    def box_at(line: RoadsideLine, s: float, offset: float, size_l: float, w: float, h: float, z0: float = 0.0,
               yaw_extra: float = 0.0) -> np.ndarray:
        p = line.point(s, offset)
        yaw = math.atan2(line.direction[1], line.direction[0]) + yaw_extra
        return np.array([p[0], p[1], z0 + h / 2, size_l, w, h, yaw])

    def bush(line: RoadsideLine, s: float, depth: float) -> None:
        cid = next_cluster[0]
        next_cluster[0] += 1
        k = int(rng.integers(1, 4))
        off0 = float(rng.uniform(0.8, max(1.0, depth - 1.0)))
        for _ in range(k):
            size_l, w, h = rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.0), rng.uniform(0.8, 2.8)
            ds, do = rng.normal(0.0, 0.8, size=2)
            yaw = float(rng.uniform(-np.pi, np.pi))
            b = box_at(line, s + ds, off0 + abs(do) + max(size_l, w) / 2, size_l, w, h, yaw_extra=yaw)
            try_add(b, VEGETATION, True, cid)

    # bus shelters first (just behind the sidewalk), then the frontages
    for line in layout.frontages:
        if rng.random() < params.shelter_prob and line.length > 20:
            size_l, w, h = rng.uniform(3.5, 5.0), rng.uniform(1.3, 1.7), rng.uniform(2.3, 2.7)
            s = rng.uniform(5.0, line.length - 5.0)
            try_add(box_at(line, s, 0.3 + w / 2, size_l, w, h), SHELTER, True)
    for line in layout.frontages:
        s = float(rng.uniform(0.0, 6.0))
        while s < line.length - 3.0:
            r = rng.random()
            if r < params.building_prob:
                size_l = min(float(rng.uniform(8.0, 30.0)), line.length - s)
                depth, h = rng.uniform(8.0, 20.0), rng.uniform(5.0, 25.0)
                setback = float(rng.uniform(1.0, 6.0))
                if size_l > 5.0:
                    try_add(box_at(line, s + size_l / 2, setback + depth / 2, size_l, depth, h), BUILDING, True)
                    if setback > 3.2 and rng.random() < 0.3:
                        bush(line, s + rng.uniform(0.0, size_l), setback - 0.3)
                s += size_l + rng.uniform(2.0, 12.0)
            elif r < params.building_prob + params.wall_prob:
                size_l = min(float(rng.uniform(8.0, 25.0)), line.length - s)
                th, h = rng.uniform(0.25, 0.5), rng.uniform(1.5, 3.0)
                if size_l > 4.0:
                    try_add(box_at(line, s + size_l / 2, 0.3 + th / 2, size_l, th, h), WALL, True)
                s += size_l + rng.uniform(2.0, 8.0)
            else:
                gap = float(rng.uniform(5.0, 15.0))
                s += gap
        n_bush = rng.poisson(params.bush_density * line.length / 100.0)
        for s in np.sort(rng.uniform(0.0, line.length, size=n_bush)):
            bush(line, float(s), 6.0)
    for line in layout.furniture_lines:
        s = float(rng.uniform(0.0, params.pole_spacing))
        while s < line.length:
            if not line.is_excluded(s - 0.5, s + 0.5):
                wd = rng.uniform(0.25, 0.35)
                h = rng.uniform(6.0, 9.0) if rng.random() < 0.7 else rng.uniform(2.5, 3.5)
                try_add(box_at(line, s, 0.0, wd, wd, h), POLE, False)
            s += params.pole_spacing * rng.uniform(0.7, 1.3)
        n_tree = rng.poisson(params.tree_density * line.length / 100.0)
        for s in np.sort(rng.uniform(0.0, line.length, size=n_tree)):
            if line.is_excluded(s - 3.0, s + 3.0):
                continue
            trunk = rng.uniform(0.3, 0.5)
            t_box = box_at(line, float(s), 0.0, trunk, trunk, 4.2)
            cl, cw_, ch = rng.uniform(2.5, 4.0), rng.uniform(2.5, 4.0), rng.uniform(2.0, 3.5)
            canopy = box_at(line, float(s), 0.0, cl, cw_, ch, z0=4.2, yaw_extra=float(rng.uniform(-np.pi, np.pi)))
            cid = next_cluster[0]
            next_cluster[0] += 1
            if try_add(t_box, VEGETATION, False, cid) and not try_add(canopy, VEGETATION, False, cid):
                boxes.pop(), kinds.pop(), cluster.pop()  # no canopy room: drop the trunk too
    if boxes:
        arr = np.array(boxes, dtype=np.float64)
        kd = np.array(kinds, dtype=np.int64)
    else:
        arr, kd = np.zeros((0, 7)), np.zeros(0, dtype=np.int64)
    lo = np.array([_REFLECTIVITY_RANGES[k][0] for k in kd])
    hi = np.array([_REFLECTIVITY_RANGES[k][1] for k in kd])
    refl = lo + (hi - lo) * rng.random(len(kd))
    return Scenery(_frozen(arr), _frozen(kd, np.int64), _frozen(refl))
