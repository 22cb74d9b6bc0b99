"""Spinning-LiDAR ray casting against box worlds.

A scene is a set of solid cuboids (``(M, 7)`` boxes ``x, y, z, l, w, h, yaw``, z at the box centre,
rotated by yaw only) standing on the ground plane ``z = 0``. :func:`cast_scan` shoots the rays of a
:class:`LidarSpec` (``channels`` elevations x ``azimuth_steps`` azimuths) from a sensor pose and
returns, per ray, the nearest hit among all boxes and the ground, so occlusion falls out of the
nearest-hit rule. Range limits, Gaussian range noise, random dropout and a simple intensity model
are applied afterwards; every random draw comes from the caller's ``numpy.random.Generator``, so the
same generator state gives the same scan byte for byte.

Why culling: a 32 x 1024 scan of a 100-box scene is 3.3 M ray-box pairs, ~0.4 s with a slab test
vectorised over the rays of each box. Each box covers a small azimuth interval and a few channels
as seen from the sensor, so only the (ray, box) pairs inside that window are tested (~22 k pairs,
~6 ms for the whole scan; see ``benchmarks/bench_lidar.py``). The culled result is identical
to the exhaustive one (``cull=False``), which the tests check bit for bit.

Frames: the sensor frame has its origin at the sensor, x along the sensor yaw, y left and z up
(no roll / pitch), so ground returns have ``z = -sensor_height``. Ray ``r`` is channel ``r //
azimuth_steps`` (ascending elevation) and azimuth column ``r % azimuth_steps``; returned points are
ordered by ray index.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

__all__ = [
    "DEFAULT_BOX_REFLECTIVITY",
    "GROUND_ID",
    "GROUND_REFLECTIVITY",
    "HIT_EPS",
    "INCIDENCE_FLOOR",
    "LidarScan",
    "LidarSpec",
    "boxes_to_sensor_frame",
    "cast_scan",
]

GROUND_ID: int = -1
"""``hit_ids`` value of a return from the ground plane."""

GROUND_REFLECTIVITY: float = 0.15
"""Reflectivity of the ground (asphalt is dark)."""

DEFAULT_BOX_REFLECTIVITY: float = 0.5
"""Reflectivity of a box when ``cast_scan`` gets ``reflectivity=None``."""

INCIDENCE_FLOOR: float = 0.2
"""Intensity fraction kept at grazing incidence: ``floor + (1 - floor) * |cos(incidence)|``."""

HIT_EPS: float = 1e-6
"""A box is hit only at ``t > HIT_EPS`` metres; a ray starting inside a box never hits that box."""

_ANGLE_EPS: float = 1e-7  # radians of slack on the culling windows, against rounding at their edges
_PAIR_CHUNK: int = 32768  # ray-box pairs per vectorised block


def _finite_number(spec_name: str, field: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"LidarSpec {spec_name!r}: {field} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"LidarSpec {spec_name!r}: {field} must be finite, got {value!r}")
    return out


def _positive_int(spec_name: str, field: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) < 1:
        raise ValueError(f"LidarSpec {spec_name!r}: {field} must be an integer >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class LidarSpec:
    """A spinning LiDAR model: beam layout, range limits and noise.

    Elevations are ``channels`` values spaced uniformly from ``fov_down_deg`` to ``fov_up_deg``
    (both included); azimuths are ``azimuth_steps`` values spaced uniformly over a full turn,
    starting at the sensor's heading. Angles are given in degrees (as datasheets quote them);
    :meth:`elevations` and :meth:`azimuths` return radians.

    Attributes:
        name: Identifier used in registries, logs and error messages.
        channels: Number of beams stacked vertically (rings).
        fov_up_deg: Elevation of the highest beam, degrees (positive = up), in (-90, 90).
        fov_down_deg: Elevation of the lowest beam, degrees; below ``fov_up_deg`` unless
            ``channels == 1``, where the single beam points at the mean of the two.
        azimuth_steps: Rays per revolution.
        max_range: No return beyond this range (metres, along the ray).
        min_range: Returns closer than this are dropped (metres), e.g. the sensor's blind zone.
        range_noise_std: Standard deviation of the Gaussian noise added to each range (metres).
        dropout: Probability that a return is lost, in ``[0, 1)``.
        intensity_noise_std: Standard deviation of the Gaussian noise added to intensity.
        azimuth_jitter: If true, each scan starts at a random azimuth phase in
            ``[0, 2 pi / azimuth_steps)`` (an unsynchronised spin): points no longer sit on the
            same angular grid every frame. One draw per scan.
        intensity_gain: Scale of the intensity model (sensor calibration differs per domain).
        intensity_falloff_m: Range scale of the mild intensity falloff ``exp(-range / falloff)``.
    """

    name: str
    channels: int
    fov_up_deg: float
    fov_down_deg: float
    azimuth_steps: int
    max_range: float
    min_range: float = 0.0
    range_noise_std: float = 0.0
    dropout: float = 0.0
    intensity_noise_std: float = 0.0
    azimuth_jitter: bool = False
    intensity_gain: float = 1.0
    intensity_falloff_m: float = 300.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"LidarSpec: name must be a non-empty string, got {self.name!r}")
        n = self.name
        channels = _positive_int(n, "channels", self.channels)
        steps = _positive_int(n, "azimuth_steps", self.azimuth_steps)
        up = _finite_number(n, "fov_up_deg", self.fov_up_deg)
        down = _finite_number(n, "fov_down_deg", self.fov_down_deg)
        for field, value in (("fov_up_deg", up), ("fov_down_deg", down)):
            if not -90.0 < value < 90.0:
                raise ValueError(f"LidarSpec {n!r}: {field} must be in (-90, 90), got {value!r}")
        if channels > 1 and not down < up:
            raise ValueError(
                f"LidarSpec {n!r}: fov_down_deg ({down!r}) must be below fov_up_deg ({up!r}) "
                f"when channels > 1"
            )
        if channels == 1 and down > up:
            raise ValueError(
                f"LidarSpec {n!r}: fov_down_deg ({down!r}) must not exceed fov_up_deg ({up!r})"
            )
        max_range = _finite_number(n, "max_range", self.max_range)
        if max_range <= 0.0:
            raise ValueError(f"LidarSpec {n!r}: max_range must be > 0, got {self.max_range!r}")
        min_range = _finite_number(n, "min_range", self.min_range)
        if not 0.0 <= min_range < max_range:
            raise ValueError(
                f"LidarSpec {n!r}: min_range must be in [0, max_range={max_range!r}), "
                f"got {self.min_range!r}"
            )
        for field in ("range_noise_std", "intensity_noise_std"):
            if _finite_number(n, field, getattr(self, field)) < 0.0:
                raise ValueError(f"LidarSpec {n!r}: {field} must be >= 0, got {getattr(self, field)!r}")
        dropout = _finite_number(n, "dropout", self.dropout)
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"LidarSpec {n!r}: dropout must be in [0, 1), got {self.dropout!r}")
        if not isinstance(self.azimuth_jitter, (bool, np.bool_)):
            raise ValueError(f"LidarSpec {n!r}: azimuth_jitter must be a bool, got {self.azimuth_jitter!r}")
        for field in ("intensity_gain", "intensity_falloff_m"):
            if _finite_number(n, field, getattr(self, field)) <= 0.0:
                raise ValueError(f"LidarSpec {n!r}: {field} must be > 0, got {getattr(self, field)!r}")
        # Normalise numeric types so that equal specs hash equal (the ray table cache keys on them).
        for field, value in (
            ("channels", channels), ("azimuth_steps", steps), ("fov_up_deg", up),
            ("fov_down_deg", down), ("max_range", max_range), ("min_range", min_range),
            ("range_noise_std", float(self.range_noise_std)), ("dropout", dropout),
            ("intensity_noise_std", float(self.intensity_noise_std)),
            ("azimuth_jitter", bool(self.azimuth_jitter)),
            ("intensity_gain", float(self.intensity_gain)),
            ("intensity_falloff_m", float(self.intensity_falloff_m)),
        ):
            object.__setattr__(self, field, value)

    @property
    def num_rays(self) -> int:
        """Rays per scan, ``channels * azimuth_steps``."""
        return self.channels * self.azimuth_steps

    @property
    def azimuth_step(self) -> float:
        """Angle between neighbouring azimuth columns, radians."""
        return 2.0 * math.pi / self.azimuth_steps

    def elevations(self) -> np.ndarray:
        """Beam elevations, radians, ascending, shape ``(channels,)``."""
        return _elevations(self.channels, self.fov_down_deg, self.fov_up_deg).copy()

    def azimuths(self, offset: float = 0.0) -> np.ndarray:
        """Column azimuths relative to the sensor heading, radians, ``offset + j * step``.

        Shape ``(azimuth_steps,)``; with ``offset = 0`` they cover ``[0, 2 pi)`` and column 0 looks
        straight ahead.
        """
        return float(offset) + np.arange(self.azimuth_steps, dtype=np.float64) * self.azimuth_step


def _elevations(channels: int, down_deg: float, up_deg: float) -> np.ndarray:
    if channels == 1:
        return np.array([math.radians(0.5 * (down_deg + up_deg))])
    down, up = math.radians(down_deg), math.radians(up_deg)
    return down + np.arange(channels, dtype=np.float64) * ((up - down) / (channels - 1))


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR sweep.

    Attributes:
        points: ``(N, 4)`` float32 ``x, y, z, intensity`` in the sensor frame (origin at the
            sensor, x along its yaw, z up: ground points have ``z ~ -sensor_height``), ordered by
            ray index. Intensity is in ``[0, 1]``.
        hit_ids: ``(N,)`` int64 id of the box each return hit, :data:`GROUND_ID` (-1) for ground.
    """

    points: np.ndarray
    hit_ids: np.ndarray

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        ids = np.asarray(self.hit_ids)
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"LidarScan: points must have shape (N, 4), got {pts.shape}")
        if ids.shape != (pts.shape[0],):
            raise ValueError(f"LidarScan: hit_ids must have shape ({pts.shape[0]},), got {ids.shape}")
        object.__setattr__(self, "points", pts.astype(np.float32, copy=False))
        object.__setattr__(self, "hit_ids", ids.astype(np.int64, copy=False))

    @property
    def num_points(self) -> int:
        """Number of returns ``N``."""
        return int(self.points.shape[0])

    @property
    def xyz(self) -> np.ndarray:
        """``(N, 3)`` float32 view of the point coordinates (sensor frame)."""
        return self.points[:, :3]


# --------------------------------------------------------------------------------------------------
# Inputs


def _as_pose(sensor_pose: np.ndarray | Sequence[float]) -> tuple[float, float, float, float]:
    pose = np.asarray(sensor_pose, dtype=np.float64)
    if pose.shape != (4,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"sensor_pose must be 4 finite numbers (x, y, z, yaw), got {sensor_pose!r}")
    if pose[2] <= 0.0:
        raise ValueError(f"sensor_pose z (height above the ground z=0) must be > 0, got {pose[2]!r}")
    return float(pose[0]), float(pose[1]), float(pose[2]), float(pose[3])


def _as_boxes(boxes: np.ndarray) -> np.ndarray:
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return arr.reshape(0, 7)
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"boxes must have shape (M, 7), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("boxes must be finite")
    if np.any(arr[:, 3:6] < 0.0):
        raise ValueError("box sizes l, w, h must be >= 0")
    return arr


def boxes_to_sensor_frame(boxes: np.ndarray, sensor_pose: np.ndarray | Sequence[float]) -> np.ndarray:
    """Express world boxes ``(M, 7)`` in the sensor frame (centre relative to the sensor, yaw minus
    the sensor yaw, unwrapped). Shared by :func:`cast_scan` and by tests / reference casters."""
    x, y, z, yaw = _as_pose(sensor_pose)
    b = _as_boxes(boxes)
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = b[:, 0] - x, b[:, 1] - y
    out = b.copy()
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = b[:, 2] - z
    out[:, 6] = b[:, 6] - yaw
    return out


def _ray_table(spec: LidarSpec, offset: float) -> tuple[np.ndarray, ...]:
    """``cos / sin`` of the elevations and of the azimuths ``offset + j * step`` (read-only)."""
    if offset == 0.0:
        return _ray_table_cached(spec.channels, spec.fov_down_deg, spec.fov_up_deg, spec.azimuth_steps)
    return _make_ray_table(spec.channels, spec.fov_down_deg, spec.fov_up_deg, spec.azimuth_steps, offset)


def _make_ray_table(channels: int, down_deg: float, up_deg: float, steps: int,
                    offset: float) -> tuple[np.ndarray, ...]:
    elev = _elevations(channels, down_deg, up_deg)
    az = offset + np.arange(steps, dtype=np.float64) * (2.0 * math.pi / steps)
    tables = (np.cos(elev), np.sin(elev), np.cos(az), np.sin(az))
    for t in tables:
        t.flags.writeable = False
    return tables


@lru_cache(maxsize=32)
def _ray_table_cached(channels: int, down_deg: float, up_deg: float, steps: int) -> tuple[np.ndarray, ...]:
    return _make_ray_table(channels, down_deg, up_deg, steps, 0.0)


# --------------------------------------------------------------------------------------------------
# Casting


class _Workspace(threading.local):
    """Per-thread scratch buffers reused across scans.

    Why: a scan makes a few dozen temporaries of 10^4 - 10^5 elements. Fresh ones are carved out
    of memory the allocator has just handed back to the OS, and re-faulting those pages cost as
    much as the arithmetic itself here (measured 2x on the slab stage in a Firecracker VM).
    Buffers only grow: at most ``_PAIR_CHUNK`` elements for pair buffers and ``num_rays`` for
    ray buffers (a few MB per thread). Nothing returned to callers aliases them.
    """

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}
        self._arange = np.arange(0, dtype=np.int64)

    def get(self, name: str, n: int, dtype: type = np.float64) -> np.ndarray:
        buf = self.buffers.get(name)
        if buf is None or buf.size < n or buf.dtype != dtype:
            buf = np.empty(max(n, 1024), dtype=dtype)
            self.buffers[name] = buf
        return buf[:n]

    def arange(self, n: int) -> np.ndarray:
        if self._arange.size < n:
            self._arange = np.arange(max(n, 1024), dtype=np.int64)
        return self._arange[:n]


_WS = _Workspace()


@dataclass(frozen=True)
class _Hits:
    """Candidate box hits (one per intersected ray-box pair)."""

    ray: np.ndarray  # int64 ray index
    t: np.ndarray  # float64 entry distance
    box: np.ndarray  # int64 position in the box array
    cos_inc: np.ndarray  # float64 |cos| of the incidence angle on the entry face

    @staticmethod
    def empty() -> "_Hits":
        return _Hits(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))


def _box_windows(spec: LidarSpec, sb: np.ndarray, offset: float, cull: bool) -> tuple[np.ndarray, ...]:
    """Per box: first channel, channel count, first column (may be negative; wraps), column count.

    Azimuth window: the angular span of the box footprint's corners, measured from the direction
    of its centre (so the +-pi seam needs no special case); boxes whose footprint contains the
    sensor get the full turn. Elevation window: bounds of ``atan2(z, rho)`` over the box, using the
    nearest and farthest horizontal distance of the footprint. Boxes farther than ``max_range``
    (exact point-box distance) get empty windows.
    """
    m = sb.shape[0]
    channels, steps = spec.channels, spec.azimuth_steps
    if not cull:
        return (np.zeros(m, np.int64), np.full(m, channels, np.int64),
                np.zeros(m, np.int64), np.full(m, steps, np.int64))
    cx, cy, cz = sb[:, 0], sb[:, 1], sb[:, 2]
    hx, hy, hz = 0.5 * sb[:, 3], 0.5 * sb[:, 4], 0.5 * sb[:, 5]
    c, s = np.cos(sb[:, 6]), np.sin(sb[:, 6])
    # Sensor (origin) in box-local coordinates, as absolute values (the box is symmetric).
    ax = np.abs(c * cx + s * cy)
    ay = np.abs(-s * cx + c * cy)
    gx, gy = np.maximum(ax - hx, 0.0), np.maximum(ay - hy, 0.0)
    gz = np.maximum(np.abs(cz) - hz, 0.0)
    rho_min = np.hypot(gx, gy)
    rho_max = np.hypot(ax + hx, ay + hy)
    in_range = np.sqrt(rho_min**2 + gz**2) <= spec.max_range

    # Azimuth window from the footprint corners, relative to the centre direction.
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sy = np.array([1.0, -1.0, 1.0, -1.0])
    kx = cx[:, None] + c[:, None] * (sx * hx[:, None]) - s[:, None] * (sy * hy[:, None])
    ky = cy[:, None] + s[:, None] * (sx * hx[:, None]) + c[:, None] * (sy * hy[:, None])
    delta = np.arctan2(cx[:, None] * ky - cy[:, None] * kx, cx[:, None] * kx + cy[:, None] * ky)
    phi = np.arctan2(cy, cx)
    step = spec.azimuth_step
    lo = phi + delta.min(axis=1) - _ANGLE_EPS
    hi = phi + delta.max(axis=1) + _ANGLE_EPS
    j_lo = np.floor((lo - offset) / step).astype(np.int64)
    j_n = np.floor((hi - offset) / step).astype(np.int64) - j_lo + 1
    # Footprint containing (or nearly touching) the sensor: the whole turn.
    around = (gx <= 1e-9) & (gy <= 1e-9)
    j_lo[around] = 0
    j_n = np.where(around, steps, np.minimum(j_n, steps))

    # Elevation window.
    zmin, zmax = cz - hz, cz + hz
    e = np.stack([np.arctan2(zmin, rho_min), np.arctan2(zmin, rho_max),
                  np.arctan2(zmax, rho_min), np.arctan2(zmax, rho_max)])
    e_lo, e_hi = e.min(axis=0) - _ANGLE_EPS, e.max(axis=0) + _ANGLE_EPS
    if channels == 1:
        e0 = math.radians(0.5 * (spec.fov_down_deg + spec.fov_up_deg))
        hit = (e_lo <= e0) & (e0 <= e_hi)
        i_lo = np.zeros(m, np.int64)
        i_n = hit.astype(np.int64)
    else:
        down = math.radians(spec.fov_down_deg)
        de = (math.radians(spec.fov_up_deg) - down) / (channels - 1)
        i_lo = np.clip(np.floor((e_lo - down) / de), 0, channels).astype(np.int64)
        i_hi = np.clip(np.ceil((e_hi - down) / de), -1, channels - 1).astype(np.int64)
        i_n = np.maximum(i_hi - i_lo + 1, 0)
    i_n[~in_range] = 0
    return i_lo, i_n, j_lo, j_n


@dataclass(frozen=True)
class _Rows:
    """Candidate rows of :func:`_box_hits`: one per (box, channel) whose z slab is entered in front
    of the sensor, each a run of ``length`` azimuth columns from ``j0``; slab bounds in the box frame."""

    box: np.ndarray
    ch: np.ndarray
    dz: np.ndarray  # sin of the channel's elevation (z of the unit ray)
    zmin: np.ndarray  # ray distances where the z slab is entered ...
    zmax: np.ndarray  # ... and left
    length: np.ndarray
    c: np.ndarray  # cos(elevation) * cos(box yaw)
    s: np.ndarray  # cos(elevation) * sin(box yaw)
    lox: np.ndarray
    hix: np.ndarray
    loy: np.ndarray
    hiy: np.ndarray
    j0: np.ndarray


def _hit_rows(spec: LidarSpec, sb: np.ndarray, offset: float, cull: bool, ce: np.ndarray,
              se: np.ndarray) -> _Rows | None:
    """The live candidate rows of the boxes ``sb`` (sensor frame; ``ce`` / ``se`` the cos / sin of
    the elevations); None when there are none."""
    i_lo, i_n, j_lo, j_n = _box_windows(spec, sb, offset, cull)
    i_n = np.where(j_n > 0, i_n, 0)
    n_rows = int(i_n.sum())
    if n_rows == 0:
        return None

    # Per box: the sensor origin o in box-local coordinates; slab k is [-h_k - o_k, h_k - o_k].
    cyaw, syaw = np.cos(sb[:, 6]), np.sin(sb[:, 6])
    ox = -(cyaw * sb[:, 0] + syaw * sb[:, 1])
    oy = syaw * sb[:, 0] - cyaw * sb[:, 1]
    oz = -sb[:, 2]
    hx, hy, hz = 0.5 * sb[:, 3], 0.5 * sb[:, 4], 0.5 * sb[:, 5]

    # Rows (box, channel) and their constants.
    row_box = np.repeat(np.arange(sb.shape[0]), i_n)
    row_ch = np.arange(n_rows) - np.repeat(np.cumsum(i_n) - i_n, i_n) + i_lo[row_box]
    dz = se[row_ch]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_dz = 1.0 / dz
        z1 = (-hz[row_box] - oz[row_box]) * inv_dz
        z2 = (hz[row_box] - oz[row_box]) * inv_dz
    row_zmin, row_zmax = np.minimum(z1, z2), np.maximum(z1, z2)
    # Keep rows whose z slab is entered at all in front of the sensor.
    live = np.flatnonzero((row_zmin <= row_zmax) & (row_zmin < np.inf) & (row_zmax > HIT_EPS))
    if live.size == 0:
        return None
    row_box, row_ch = row_box[live], row_ch[live]
    return _Rows(
        box=row_box, ch=row_ch, dz=dz[live], zmin=row_zmin[live], zmax=row_zmax[live], length=j_n[row_box],
        # ray (horizontal part) rotated into the box frame: ux = c cos(a) + s sin(a), uy = c sin(a) - s cos(a)
        c=ce[row_ch] * cyaw[row_box], s=ce[row_ch] * syaw[row_box],
        lox=-hx[row_box] - ox[row_box], hix=hx[row_box] - ox[row_box],
        loy=-hy[row_box] - oy[row_box], hiy=hy[row_box] - oy[row_box],
        j0=j_lo[row_box],
    )


def _box_hits(spec: LidarSpec, sb: np.ndarray, offset: float, cull: bool) -> _Hits:
    """All ray-box intersections inside the boxes' culling windows (``sb`` in the sensor frame).

    Candidates are organised in *rows* (:class:`_Rows`): one per (box, channel) of a box's window,
    each a run of consecutive azimuth columns (wrapping at ``azimuth_steps``). Per row, the z slab
    (which does not depend on azimuth) and the yaw / elevation products are computed once; per
    pair only the x / y slabs remain. Pairs are processed in blocks of whole rows (about
    ``_PAIR_CHUNK`` pairs) in preallocated buffers (``out=``, see :class:`_Workspace`).
    """
    ce, se, ca, sa = _ray_table(spec, offset)
    rows = _hit_rows(spec, sb, offset, cull, ce, se)
    if rows is None:
        return _Hits.empty()
    # Blocks of whole rows with at most about _PAIR_CHUNK pairs each (a row has <= steps pairs).
    cum = np.cumsum(rows.length)
    cuts = np.searchsorted(cum, np.arange(_PAIR_CHUNK, int(cum[-1]), _PAIR_CHUNK), side="right")
    edges = np.unique(np.concatenate([[0], cuts, [rows.box.size]]))
    found: list[_Hits] = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for a, b in zip(edges[:-1].tolist(), edges[1:].tolist()):
            block = _block_hits(rows, a, b, ca, sa, spec.azimuth_steps)
            if block is not None:
                found.append(block)
    if not found:
        return _Hits.empty()
    if len(found) == 1:
        return found[0]
    return _Hits(np.concatenate([h.ray for h in found]), np.concatenate([h.t for h in found]),
                 np.concatenate([h.box for h in found]), np.concatenate([h.cos_inc for h in found]))


def _block_hits(rows: _Rows, a: int, b: int, ca: np.ndarray, sa: np.ndarray, steps: int) -> _Hits | None:
    """Slab tests of every (ray, box) pair of rows ``a:b``; the hits, or None when there are none."""
    ws = _WS
    lens = rows.length[a:b]
    total = int(lens.sum())
    starts = np.cumsum(lens) - lens
    # pr: position (within this block) of each pair's row.
    pr = ws.get("pr", total, np.int64)
    pr.fill(0)
    pr[starts[1:]] = 1
    np.cumsum(pr, out=pr)
    # Azimuth column of each pair: j0 + (k - start), wrapped.
    col = ws.get("col", total, np.int64)
    np.take(rows.j0[a:b] - starts, pr, out=col, mode="clip")
    col += ws.arange(total)
    np.remainder(col, steps, out=col)

    def gather(name: str, row_values: np.ndarray) -> np.ndarray:
        return np.take(row_values[a:b], pr, out=ws.get(name, total), mode="clip")

    cos_a = np.take(ca, col, out=ws.get("f0", total), mode="clip")
    sin_a = np.take(sa, col, out=ws.get("f1", total), mode="clip")
    rc, rs = gather("f2", rows.c), gather("f3", rows.s)
    tmp = ws.get("f4", total)
    ux = np.multiply(rc, cos_a, out=ws.get("ux", total))
    ux += np.multiply(rs, sin_a, out=tmp)
    uy = np.multiply(rc, sin_a, out=ws.get("uy", total))
    uy -= np.multiply(rs, cos_a, out=tmp)
    inv_x = np.divide(1.0, ux, out=rc)
    inv_y = np.divide(1.0, uy, out=rs)
    x1, x2 = gather("x1", rows.lox), gather("x2", rows.hix)
    y1, y2 = gather("y1", rows.loy), gather("y2", rows.hiy)
    x1 *= inv_x
    x2 *= inv_x
    y1 *= inv_y
    y2 *= inv_y
    txmin = np.minimum(x1, x2, out=cos_a)
    tymin = np.minimum(y1, y2, out=sin_a)
    tfar = np.maximum(x1, x2, out=x2)
    np.minimum(tfar, np.maximum(y1, y2, out=y2), out=tfar)
    np.minimum(tfar, gather("x1", rows.zmax), out=tfar)
    tnear = np.maximum(txmin, tymin, out=tmp)
    np.maximum(tnear, gather("y1", rows.zmin), out=tnear)
    ok = np.less_equal(tnear, tfar, out=ws.get("m0", total, np.bool_))
    ok &= np.greater(tnear, HIT_EPS, out=ws.get("m1", total, np.bool_))
    hit = np.flatnonzero(ok)
    if hit.size == 0:
        return None
    hr = pr[hit] + a  # live-row index of each hit
    ez = rows.zmin[hr]
    ex, ey = txmin[hit], tymin[hit]
    # Incidence on the entry face: the axis whose slab is entered last.
    cos_inc = np.where(ex >= ey, ux[hit], uy[hit])
    cos_inc = np.where(np.maximum(ex, ey, out=ex) >= ez, cos_inc, rows.dz[hr])
    np.abs(cos_inc, out=cos_inc)
    return _Hits(rows.ch[hr] * steps + col[hit], tnear[hit], rows.box[hr], cos_inc)


def cast_scan(
    spec: LidarSpec,
    sensor_pose: np.ndarray | Sequence[float],
    boxes: np.ndarray,
    box_ids: np.ndarray | Sequence[int],
    rng: np.random.Generator,
    reflectivity: np.ndarray | None = None,
    exclude_ids: np.ndarray | Sequence[int] = (),
    *,
    cull: bool = True,
) -> LidarScan:
    """Cast one sweep of ``spec`` from ``sensor_pose`` into a world of boxes on the ground z = 0.

    Args:
        spec: The sensor model.
        sensor_pose: ``(4,)`` world ``x, y, z, yaw``; ``z`` is the sensor height above the ground
            (must be > 0).
        boxes: ``(M, 7)`` world boxes ``x, y, z, l, w, h, yaw`` (z at the centre), solid cuboids.
        box_ids: ``(M,)`` non-negative integer ids reported in ``hit_ids``.
        rng: Source of every random draw (azimuth phase, dropout, range and intensity noise).
            Draw order: phase (if ``azimuth_jitter``), dropout uniforms, range normals, intensity
            normals; a draw is skipped when its parameter is 0.
        reflectivity: ``(M,)`` per-box reflectivity in [0, 1]; default
            :data:`DEFAULT_BOX_REFLECTIVITY`. The ground has :data:`GROUND_REFLECTIVITY`.
        exclude_ids: Ids of boxes that are invisible to this sensor, e.g. the agent's own vehicle
            (its box encloses the sensor or sits right below it). Rays that start inside any box
            never hit that box anyway.
        cull: Test only the ray-box pairs inside each box's azimuth / elevation / range window.
            ``False`` tests every pair (a slow reference; results are identical).

    Returns:
        The scan, points in the sensor frame ordered by ray index.

    Model: per ray, the nearest of all box entries (slab test, ``t > HIT_EPS``; ties go to the
    earliest box) and the ground (downward rays, ``t = height / -dz``; a box at the same distance
    wins); returns whose true range is outside ``[min_range, max_range]`` are dropped; then
    dropout, Gaussian range noise along the ray (clipped at 0), and intensity
    ``gain * reflectivity * (floor + (1 - floor) |cos incidence|) * exp(-range / falloff) +
    noise`` clipped to [0, 1].
    """
    _, _, height, _ = _as_pose(sensor_pose)
    world, ids, refl, excl = _cast_inputs(boxes, box_ids, reflectivity, exclude_ids)
    offset = float(rng.uniform(0.0, spec.azimuth_step)) if spec.azimuth_jitter else 0.0
    keep = np.flatnonzero(~np.isin(ids, excl)) if excl.size else np.arange(world.shape[0])
    ids, refl = ids[keep], refl[keep]
    hits = _box_hits(spec, boxes_to_sensor_frame(world[keep], sensor_pose), offset, cull)
    tables = _ray_table(spec, offset)
    se = tables[1]
    t_ray, src, win = _nearest_returns(spec, hits, height, se)
    rays = _returned_rays(spec, t_ray, rng)
    n = rays.size
    ws = _WS
    t_true = np.take(t_ray, rays, out=ws.get("t_true", n))
    who = np.take(src, rays, out=ws.get("who", n, np.int64))
    on_box = np.flatnonzero(who >= 0)
    box_win = win[who[on_box]]
    hit_ids = np.full(n, GROUND_ID, dtype=np.int64)
    hit_ids[on_box] = ids[hits.box[box_win]]
    ch, col = np.divmod(rays, spec.azimuth_steps, out=(ws.get("ch", n, np.int64), ws.get("col_out", n, np.int64)))
    cos_inc = np.abs(np.take(se, ch, out=ws.get("cos", n)), out=ws.get("cos", n))
    cos_inc[on_box] = hits.cos_inc[box_win]
    r_ray = ws.get("refl", n)
    r_ray.fill(GROUND_REFLECTIVITY)
    r_ray[on_box] = refl[hits.box[box_win]]
    points = _scan_points(spec, rng, tables, t_true, ch, col, cos_inc, r_ray)
    return LidarScan(points=points, hit_ids=hit_ids)


def _cast_inputs(boxes: np.ndarray, box_ids: np.ndarray | Sequence[int], reflectivity: np.ndarray | None,
                 exclude_ids: np.ndarray | Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Checked ``boxes`` ``(M, 7)``, ids ``(M,)`` int64, reflectivity ``(M,)`` and excluded ids of :func:`cast_scan`."""
    world = _as_boxes(boxes)
    m = world.shape[0]
    ids = np.asarray(box_ids)
    if ids.shape != (m,):
        raise ValueError(f"box_ids must have shape ({m},), got {ids.shape}")
    if m and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"box_ids must be integers, got dtype {ids.dtype}")
    ids = ids.astype(np.int64, copy=False)
    if np.any(ids < 0):
        raise ValueError("box_ids must be >= 0 (-1 is reserved for ground returns)")
    if reflectivity is None:
        refl = np.full(m, DEFAULT_BOX_REFLECTIVITY)
    else:
        refl = np.asarray(reflectivity, dtype=np.float64)
        if refl.shape != (m,) or not np.all((refl >= 0.0) & (refl <= 1.0)):
            raise ValueError(f"reflectivity must be ({m},) values in [0, 1]")
    return world, ids, refl, np.asarray(exclude_ids, dtype=np.int64).ravel()


def _nearest_returns(spec: LidarSpec, hits: _Hits, height: float,
                     se: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray: range of the nearest return (box or ground; ``se`` the sin of the elevations), and
    which box hit won (index into the returned ``win``, the winning entries of ``hits``) or -1."""
    n_rays, steps = spec.num_rays, spec.azimuth_steps
    ws = _WS
    # Nearest box hit per ray; ties go to the lowest box position (deterministic).
    best_t = ws.get("best_t", n_rays)
    best_t.fill(np.inf)
    np.minimum.at(best_t, hits.ray, hits.t)
    win = np.flatnonzero(hits.t == best_t[hits.ray])
    best_box = ws.get("best_box", n_rays, np.int64)
    best_box.fill(np.iinfo(np.int64).max)
    np.minimum.at(best_box, hits.ray[win], hits.box[win])
    win = win[hits.box[win] == best_box[hits.ray[win]]]
    # The ground plane z = -height (sensor frame) is at the same range for a whole channel.
    with np.errstate(divide="ignore"):
        t_ground = np.where(se < 0.0, -height / np.where(se < 0.0, se, -1.0), np.inf)
    w_ray = hits.ray[win]
    nearer = hits.t[win] <= t_ground[w_ray // steps]
    w_ray, win = w_ray[nearer], win[nearer]
    t_ray = ws.get("t_ray", n_rays)
    t_ray.reshape(spec.channels, steps)[:] = t_ground[:, None]
    t_ray[w_ray] = hits.t[win]
    src = ws.get("src", n_rays, np.int64)
    src.fill(-1)
    src[w_ray] = np.arange(w_ray.size)
    return t_ray, src, win


def _returned_rays(spec: LidarSpec, t_ray: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices of the rays whose return is within range and survives dropout."""
    ws = _WS
    n_rays = spec.num_rays
    valid = np.greater_equal(t_ray, spec.min_range, out=ws.get("valid", n_rays, np.bool_))
    valid &= np.less_equal(t_ray, spec.max_range, out=ws.get("valid2", n_rays, np.bool_))
    rays = np.flatnonzero(valid)
    if spec.dropout > 0.0:
        u = rng.random(out=ws.get("u", rays.size))
        rays = rays[u >= spec.dropout]
    return rays


def _scan_points(spec: LidarSpec, rng: np.random.Generator, tables: tuple[np.ndarray, ...], t_true: np.ndarray,
                 ch: np.ndarray, col: np.ndarray, cos_inc: np.ndarray, r_ray: np.ndarray) -> np.ndarray:
    """``(n, 4)`` float32 points of the returns: noisy range along the ray, and intensity.

    ``cos_inc`` and ``r_ray`` (|cos| of the incidence angle and reflectivity per return) are
    workspace buffers, overwritten here; ``tables`` is :func:`_ray_table`'s.
    """
    ce, se, ca, sa = tables
    ws = _WS
    n = t_true.size
    points = np.empty((n, 4), dtype=np.float32)
    t_meas = t_true
    if spec.range_noise_std > 0.0:
        noise = rng.standard_normal(out=ws.get("noise", n))
        t_meas = np.multiply(noise, spec.range_noise_std, out=ws.get("t_meas", n))
        t_meas += t_true
        np.maximum(t_meas, 0.0, out=t_meas)
    # Intensity, in the points array's last column.
    inten = np.multiply(cos_inc, 1.0 - INCIDENCE_FLOOR, out=cos_inc)
    inten += INCIDENCE_FLOOR
    inten *= r_ray
    np.multiply(t_true, -1.0 / spec.intensity_falloff_m, out=r_ray)
    inten *= np.exp(r_ray, out=r_ray)
    inten *= spec.intensity_gain
    if spec.intensity_noise_std > 0.0:
        noise = rng.standard_normal(out=ws.get("noise", n))
        noise *= spec.intensity_noise_std
        inten += noise
    np.clip(inten, 0.0, 1.0, out=inten)
    points[:, 3] = inten
    # Coordinates: t (cos e cos a, cos e sin a, sin e).
    horiz = np.multiply(t_meas, np.take(ce, ch, out=r_ray), out=r_ray)
    points[:, 0] = np.multiply(horiz, np.take(ca, col, out=inten), out=inten)
    points[:, 1] = np.multiply(horiz, np.take(sa, col, out=inten), out=inten)
    points[:, 2] = np.multiply(t_meas, np.take(se, ch, out=inten), out=inten)
    return points
