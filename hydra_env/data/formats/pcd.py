"""Point clouds as ``.pcd`` files (PCL's format): read by a strict reader of our own, written with ``pypcd4``.

Reading takes any of PCL's encodings (ascii, binary, binary_compressed) and any field order:

* ``x y z`` (float32 or float64) are required; rows with a non-finite coordinate are dropped (a
  documented repair: PCL marks missing returns with NaN);
* intensity comes from an ``intensity`` field if there is one, else from the red channel of a
  packed ``rgb`` / ``rgba`` field divided by 255 (Open3D keeps LiDAR intensity there: OPV2V's
  files, read by OpenCOOD as ``colors[:, 0]``), else it is 0;
* ``hit_id`` (int32), a hydra-env extension, holds the world id each return hit
  (``GROUND_ID`` for the ground); readers use it when present, else derive hit ids from boxes.

Writing makes the two layouts' files: ``style="opv2v"`` writes ``x y z rgb intensity`` (the packed
colour for OpenCOOD / Open3D, ``TYPE U`` as Open3D 0.20 writes it, and the exact float32 intensity
for us), ``style="dair"`` writes DAIR's
``x y z intensity``; both add ``hit_id`` when given. Open3D and PCL skip fields they do not know,
so the extra fields keep the files readable by the reference tools. float32 values are written
as their bits (binary encodings), so they read back exactly.

A file is read whole into memory first, and only if it is a regular file of at most
:data:`PCD_MAX_BYTES` (:func:`hydra_env.core.files.read_regular_file`): a FIFO, a device (a symlink
to ``/dev/zero``) or a directory is a :class:`DatasetFormatError` at once, never a hang or an
exhausted memory. A header is then trusted for nothing (issue 28); the reader refuses, naming the
file and the header field:

* a header over :data:`PCD_MAX_HEADER_BYTES` without a ``DATA`` line, a line that is not ASCII, an
  unknown or repeated key, numbers that are not ASCII digits;
* ``FIELDS`` / ``SIZE`` / ``TYPE`` / ``COUNT`` of different lengths, a field named twice, a
  ``TYPE``/``SIZE`` pair PCL has not, more than :data:`PCD_MAX_FIELDS` fields or a ``COUNT`` over
  :data:`PCD_MAX_COUNT`;
* ``WIDTH x HEIGHT != POINTS``, or ``POINTS`` over :data:`PCD_MAX_POINTS`;
* ``x y z`` that are not floats (``TYPE F``, ``SIZE`` 4 or 8, ``COUNT`` 1): integer coordinates are
  refused, not converted; an ``intensity``, ``rgb`` or ``hit_id`` of ``COUNT`` > 1, an ``rgb`` not
  32 bits, a ``hit_id`` that is not an integer of at most 32 bits (int64 for ``I 8``);
* a body that is not exactly what the header says: binary ``POINTS x row size`` bytes; ascii
  ``POINTS`` rows of the fields' values; binary_compressed a compressed size equal to the bytes
  that follow and an uncompressed size equal to ``POINTS x row size`` and at most
  :data:`PCD_LZF_MAX_RATIO` times the compressed size (checked before anything is decompressed).
"""

from __future__ import annotations

import io
import os
import re
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from hydra_env.core.files import UnsafeFileError, read_regular_file
from hydra_env.data.formats.errors import DatasetFormatError

__all__ = ["ENCODINGS", "HIT_ID_FIELD", "PCD_LZF_MAX_RATIO", "PCD_MAX_BYTES", "PCD_MAX_COUNT", "PCD_MAX_FIELDS",
           "PCD_MAX_HEADER_BYTES", "PCD_MAX_POINTS", "PointCloudData", "encode_pcd", "read_cloud_file", "read_pcd"]

HIT_ID_FIELD = "hit_id"
"""Name of the optional per-point hit id field (a hydra-env extension of both layouts)."""

PCD_MAX_BYTES = 256 * 2**20
"""The largest ``.pcd`` file :func:`read_pcd` reads (256 MiB). An OPV2V or DAIR-V2X scan is 1 to 6 MB
(about 100k points, binary), and a 128-beam scan in ascii some tens of MB; 256 MiB also holds 16M
points of ``x y z intensity`` in binary."""

PCD_MAX_HEADER_BYTES = 64 * 2**10
"""The ``DATA`` line must end within the first 64 KiB (PCL's headers are some 200 bytes)."""

PCD_MAX_POINTS = 2**24
"""Largest ``POINTS`` (and ``WIDTH``, ``HEIGHT``) a header may state (16M: what :data:`PCD_MAX_BYTES`
holds of ``x y z intensity``; a scan has some 100k)."""

PCD_MAX_FIELDS = 64
"""Most fields a header may list (OPV2V's files have 5, DAIR's 4, hydra-env's exports 6)."""

PCD_MAX_COUNT = 1024
"""Largest ``COUNT`` of one field (PCL's widest descriptor, VFH, has 308)."""

PCD_LZF_MAX_RATIO = 100
"""LZF encodes at most 264 repeated bytes in 3 (a ratio of 88): a binary_compressed body claiming
more than 100 times its compressed size is refused before anything is allocated for it."""

ENCODINGS = ("ascii", "binary", "binary_compressed")
"""PCL encodings; the writers default to ``binary`` (what Open3D writes). ``ascii`` prints floats
with 10 decimals, which is not exact for float32 values below ~1e-2 in magnitude."""

_NUMPY_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
                ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
"""PCL's ``TYPE`` / ``SIZE`` pairs (little-endian, as PCL, Open3D and pypcd4 write them)."""

_HEADER_KEYS = ("version", "fields", "size", "type", "count", "width", "height", "viewpoint", "points", "data")
_DIGITS = re.compile(r"[0-9]{1,12}")
_FIELD_NAME = re.compile(r"[A-Za-z0-9_]{1,64}")


def _pypcd4() -> Any:
    try:
        import pypcd4
    except ImportError as exc:
        raise ImportError("reading or writing .pcd files needs pypcd4: pip install 'hydra-env[datasets]'") from exc
    return pypcd4


@dataclass(frozen=True, eq=False)
class PointCloudData:
    """A cloud read from a file: ``points`` ``(N, 4)`` float32 ``x, y, z, intensity`` in the file's
    frame, and ``hit_ids`` ``(N,)`` int64 when the file has the ``hit_id`` field, else None."""

    points: np.ndarray
    hit_ids: np.ndarray | None


@dataclass(frozen=True)
class _Header:
    """A checked header: the body's row dtype (one field per ``FIELDS`` entry), its row count,
    encoding and where the body starts."""

    dtype: np.dtype
    points: int
    encoding: str
    body: int


def _fail(path: str | os.PathLike[str], problem: str) -> DatasetFormatError:
    """``DatasetFormatError`` reading ``<path>: not a readable .pcd file: <problem>``."""
    return DatasetFormatError(f"{path}: not a readable .pcd file: {problem}", path)


def _header_lines(raw: bytes, path: str | os.PathLike[str]) -> tuple[dict[str, list[str]], int]:
    """The header's ``key -> values`` (keys lower-cased, each once) and the offset of the body."""
    entries: dict[str, list[str]] = {}
    pos = 0
    while "data" not in entries:
        if pos >= min(len(raw), PCD_MAX_HEADER_BYTES):
            where = "file" if len(raw) <= PCD_MAX_HEADER_BYTES else f"first {PCD_MAX_HEADER_BYTES} bytes"
            raise _fail(path, f"header has no DATA line in the {where} (pcd.PCD_MAX_HEADER_BYTES)")
        nl = raw.find(b"\n", pos, PCD_MAX_HEADER_BYTES)
        end = nl if nl >= 0 else min(len(raw), PCD_MAX_HEADER_BYTES)
        line, pos = raw[pos:end], end + 1
        try:
            text = line.decode("ascii").strip()
        except UnicodeDecodeError:
            raise _fail(path, f"header line {line[:40]!r} is not ASCII") from None
        if not text or text.startswith("#"):
            continue
        key, *values = text.split()
        key = key.lower()
        if key not in _HEADER_KEYS:
            raise _fail(path, f"header has an unknown line {text[:60]!r} (PCL's keys: {' '.join(_HEADER_KEYS).upper()})")
        if key in entries:
            raise _fail(path, f"header states {key.upper()} twice")
        entries[key] = values
    return entries, min(pos, len(raw))


def _whole(values: list[str], key: str, path: str | os.PathLike[str], high: int, bound: str,
           count: int | None = 1) -> list[int]:
    """A header line's values as ints in ``[0, high]`` (the constant ``bound``; ASCII digits; ``count``
    of them unless None)."""
    if count is not None and len(values) != count:
        raise _fail(path, f"header field {key.upper()} must hold {count} value(s); got {' '.join(values)[:60]!r}")
    if not all(_DIGITS.fullmatch(v) for v in values) or any(int(v) > high for v in values):
        raise _fail(path, f"header field {key.upper()} must be whole numbers of ASCII digits, at most {high} "
                          f"({bound}); got {' '.join(values)[:60]!r}")
    return [int(v) for v in values]


def _row_dtype(entries: dict[str, list[str]], path: str | os.PathLike[str]) -> np.dtype:
    """The row dtype of ``FIELDS`` / ``SIZE`` / ``TYPE`` / ``COUNT`` (padding fields ``_`` renamed)."""
    for key in ("fields", "size", "type"):
        if key not in entries:
            raise _fail(path, f"header has no {key.upper()} line")
    names = entries["fields"]
    if not 1 <= len(names) <= PCD_MAX_FIELDS:
        raise _fail(path, f"header field FIELDS must list 1 to {PCD_MAX_FIELDS} fields (pcd.PCD_MAX_FIELDS); "
                          f"got {len(names)}")
    sizes = _whole(entries["size"], "size", path, 8, "PCL's widest type", None)
    counts = (_whole(entries["count"], "count", path, PCD_MAX_COUNT, "pcd.PCD_MAX_COUNT", None) if "count" in entries
              else [1] * len(names))
    types = entries["type"]
    for key, values in (("size", sizes), ("type", types), ("count", counts)):
        if len(values) != len(names):
            raise _fail(path, f"header field {key.upper()} lists {len(values)} values for {len(names)} FIELDS")
    columns = []
    for i, (name, size, kind, count) in enumerate(zip(names, sizes, types, counts)):
        if not _FIELD_NAME.fullmatch(name):
            raise _fail(path, f"header field FIELDS has a name that is not [A-Za-z0-9_]: {name[:40]!r}")
        if name != "_" and name in names[:i]:
            raise _fail(path, f"header field FIELDS names {name!r} twice")
        if (kind, size) not in _NUMPY_TYPES or count < 1:
            raise _fail(path, f"header field {name!r} has TYPE {kind} SIZE {size} COUNT {count}, which PCL has not")
        base = _NUMPY_TYPES[(kind, size)]
        columns.append((f"_pad{i}" if name == "_" else name, base, (count,)) if count > 1 else
                       (f"_pad{i}" if name == "_" else name, base))
    return np.dtype(columns)


def _check_fields(dtype: np.dtype, path: str | os.PathLike[str]) -> None:
    """The fields read: ``x y z`` floats; ``intensity``, ``rgb`` / ``rgba`` and ``hit_id`` single
    values, ``rgb`` 32 bits, ``hit_id`` an integer (module docstring)."""
    names = dtype.names or ()
    missing = [f for f in ("x", "y", "z") if f not in names]
    if missing:
        raise DatasetFormatError(f"{path}: point cloud has no field(s) {missing} (fields: {list(names)})", path)
    for name in names:
        sub = dtype[name]
        if name in ("x", "y", "z") and (sub.shape or sub.kind != "f"):
            raise _fail(path, f"field {name!r} must be a float (TYPE F, SIZE 4 or 8, COUNT 1); got {sub.base.str} "
                              f"x {sub.shape or 1}: integer coordinates are refused, not converted")
        if name in ("intensity", "rgb", "rgba", HIT_ID_FIELD) and sub.shape:
            raise _fail(path, f"field {name!r} must have COUNT 1; got {sub.shape[0]}")
        if name in ("rgb", "rgba") and sub.itemsize != 4:
            raise _fail(path, f"field {name!r} must be a packed 32-bit colour (SIZE 4); got SIZE {sub.itemsize}")
        if name == HIT_ID_FIELD and not (sub.kind == "i" or (sub.kind == "u" and sub.itemsize <= 4)):
            raise _fail(path, f"field {name!r} must be an integer (TYPE I, or TYPE U of SIZE <= 4); got {sub.str}")


def _parse_header(raw: bytes, path: str | os.PathLike[str]) -> _Header:
    """The checked header of a ``.pcd`` file's bytes (module docstring)."""
    entries, body = _header_lines(raw, path)
    dtype = _row_dtype(entries, path)
    if "width" not in entries or "points" not in entries:
        raise _fail(path, "header has no " + ("WIDTH" if "width" not in entries else "POINTS") + " line")
    width = _whole(entries["width"], "width", path, PCD_MAX_POINTS, "pcd.PCD_MAX_POINTS")[0]
    height = _whole(entries["height"], "height", path, PCD_MAX_POINTS, "pcd.PCD_MAX_POINTS")[0] if "height" in entries else 1
    points = _whole(entries["points"], "points", path, PCD_MAX_POINTS, "pcd.PCD_MAX_POINTS")[0]
    if width * height != points:
        raise _fail(path, f"header says WIDTH {width} x HEIGHT {height} = {width * height} points but POINTS {points}")
    encoding = " ".join(entries["data"])
    if encoding not in ENCODINGS:
        raise _fail(path, f"header field DATA must be one of {ENCODINGS}; got {encoding[:40]!r}")
    _check_fields(dtype, path)
    return _Header(dtype, points, encoding, body)


def _decode_binary(header: _Header, raw: bytes, path: str | os.PathLike[str]) -> np.ndarray:
    """Rows of a binary body: exactly ``POINTS x row size`` bytes."""
    expected, got = header.points * header.dtype.itemsize, len(raw) - header.body
    if got != expected:
        raise _fail(path, f"binary body is {got} bytes but the header's POINTS {header.points} x "
                          f"{header.dtype.itemsize}-byte rows make {expected}")
    return np.frombuffer(raw, header.dtype, count=header.points, offset=header.body)


def _decode_ascii(header: _Header, raw: bytes, path: str | os.PathLike[str]) -> np.ndarray:
    """Rows of an ascii body: exactly ``POINTS`` lines of the fields' values."""
    body = raw[header.body:]
    if not body.strip():
        rows = np.empty(0, header.dtype)
    else:
        try:
            rows = np.loadtxt(io.BytesIO(body), dtype=header.dtype, ndmin=1)
        except (ValueError, UnicodeDecodeError) as exc:
            raise _fail(path, f"ascii body is not rows of the header's fields ({str(exc).splitlines()[0]})") from None
    if len(rows) != header.points:
        raise _fail(path, f"ascii body has {len(rows)} rows but the header's POINTS is {header.points}")
    return rows


def _decode_compressed(header: _Header, raw: bytes, path: str | os.PathLike[str]) -> np.ndarray:
    """Rows of a binary_compressed body: the sizes checked before LZF allocates anything."""
    body = raw[header.body:]
    expected = header.points * header.dtype.itemsize
    if len(body) < 8:
        if header.points == 0 and not body:
            return np.empty(0, header.dtype)
        raise _fail(path, f"binary_compressed body is {len(body)} bytes, too short for its two sizes")
    compressed, uncompressed = struct.unpack("<II", body[:8])
    if compressed != len(body) - 8:
        raise _fail(path, f"binary_compressed body says {compressed} compressed bytes but {len(body) - 8} follow")
    if uncompressed != expected:
        raise _fail(path, f"binary_compressed body says {uncompressed} bytes uncompressed but the header's POINTS "
                          f"{header.points} x {header.dtype.itemsize}-byte rows make {expected}")
    if uncompressed > PCD_LZF_MAX_RATIO * max(compressed, 1):
        raise _fail(path, f"binary_compressed body claims {uncompressed} bytes from {compressed}: more than "
                          f"{PCD_LZF_MAX_RATIO} times (pcd.PCD_LZF_MAX_RATIO), which LZF cannot do")
    if uncompressed == 0:
        return np.empty(0, header.dtype)
    _pypcd4()  # python-lzf comes with pypcd4
    import lzf

    try:
        flat = lzf.decompress(body[8:], uncompressed)
    except ValueError as exc:
        raise _fail(path, f"binary_compressed body does not decompress ({exc})") from None
    if flat is None or len(flat) != uncompressed:
        raise _fail(path, f"binary_compressed body does not decompress to the {uncompressed} bytes it says")
    rows = np.zeros(header.points, header.dtype)
    offset = 0
    for name in header.dtype.names or ():  # PCL's layout: each field's values of every point, in turn
        sub = header.dtype[name]
        rows[name] = np.frombuffer(flat, sub.base, count=header.points * max(1, int(np.prod(sub.shape))),
                                   offset=offset).reshape((header.points,) + sub.shape)
        offset += header.points * sub.itemsize
    return rows


_DECODERS = {"ascii": _decode_ascii, "binary": _decode_binary, "binary_compressed": _decode_compressed}


def read_cloud_file(path: str | os.PathLike[str], max_bytes: int, bound: str) -> bytes:
    """The bytes of a point cloud file (``.pcd``, V2X-Real's ``.bin``): a regular file of at most
    ``max_bytes`` (``bound`` names the limit), else a :class:`DatasetFormatError` naming it."""
    try:
        return read_regular_file(path, "point cloud file", max_bytes, bound)
    except FileNotFoundError:
        raise DatasetFormatError(f"{path}: point cloud file is missing", path) from None
    except UnsafeFileError as exc:
        raise DatasetFormatError(f"{path}: {exc.what} {exc.problem}", path) from exc
    except OSError as exc:
        raise DatasetFormatError(f"{path}: point cloud file cannot be read ({exc.strerror or exc})", path) from exc


def read_pcd(path: str | os.PathLike[str]) -> PointCloudData:
    """Read a ``.pcd`` file (module docstring); a missing, truncated or malformed file, one without
    ``x y z``, one whose header and body disagree, or one that is not a regular file or is over
    :data:`PCD_MAX_BYTES`, raises :class:`DatasetFormatError` naming it."""
    raw = read_cloud_file(path, PCD_MAX_BYTES, "a .pcd file (pcd.PCD_MAX_BYTES)")
    header = _parse_header(raw, path)
    data = _DECODERS[header.encoding](header, raw, path)
    names = data.dtype.names or ()
    n = len(data)
    points = np.empty((n, 4), dtype=np.float32)
    for i, f in enumerate(("x", "y", "z")):
        points[:, i] = data[f]
    if "intensity" in names:
        points[:, 3] = data["intensity"]
    elif "rgb" in names or "rgba" in names:
        packed = np.ascontiguousarray(data["rgb" if "rgb" in names else "rgba"])
        packed = packed.astype(np.float32) if packed.dtype.kind == "f" else packed.astype(np.uint32)
        points[:, 3] = ((packed.view(np.uint32) >> 16) & 255).astype(np.float32) / np.float32(255.0)
    else:
        points[:, 3] = 0.0
    hit_ids = np.asarray(data[HIT_ID_FIELD], dtype=np.int64) if HIT_ID_FIELD in names else None
    finite = np.isfinite(points[:, :3]).all(axis=1)
    if not finite.all():
        points = points[finite]
        hit_ids = None if hit_ids is None else hit_ids[finite]
    return PointCloudData(points, hit_ids)


def _packed_red(intensity: np.ndarray) -> np.ndarray:
    """Open3D's packed colour, ``(R << 16) | (G << 8) | B`` as uint32 (``TYPE U``, as Open3D 0.20 writes
    it), with ``round(255 * clip(intensity, 0, 1))`` in every channel (grey). Open3D <= 0.19 wrote the
    same bytes as ``TYPE F``; in ascii that float prints as 0.0000000000 (a denormal), so OpenCOOD read
    no intensity from such a file: ``TYPE U`` prints the integer."""
    level = np.rint(np.clip(intensity.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint32)
    return ((level << 16) | (level << 8) | level).astype(np.uint32)


def encode_pcd(points: np.ndarray, hit_ids: np.ndarray | None = None, style: str = "opv2v",
               encoding: str = "binary") -> bytes:
    """The bytes of a ``.pcd`` file holding ``points`` ``(N, 4)`` (``x, y, z, intensity``, cast to
    float32) and optionally ``hit_ids`` ``(N,)`` (must fit int32); ``style`` and ``encoding`` as in
    the module docstring."""
    pypcd4 = _pypcd4()
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"encode_pcd points must be (N, 4); got shape {pts.shape}")
    if style not in ("opv2v", "dair"):
        raise ValueError(f"encode_pcd style must be 'opv2v' or 'dair'; got {style!r}")
    if encoding not in ENCODINGS:
        raise ValueError(f"encode_pcd encoding must be one of {ENCODINGS}; got {encoding!r}")
    pts = np.ascontiguousarray(pts, dtype=np.float32)
    columns = [pts[:, 0], pts[:, 1], pts[:, 2]]
    fields, types = ["x", "y", "z"], [np.float32] * 3
    if style == "opv2v":
        columns.append(_packed_red(pts[:, 3]))
        fields.append("rgb")
        types.append(np.uint32)
    columns.append(pts[:, 3])
    fields.append("intensity")
    types.append(np.float32)
    if hit_ids is not None:
        ids = np.asarray(hit_ids)
        if ids.shape != (len(pts),):
            raise ValueError(f"encode_pcd hit_ids must be ({len(pts)},); got shape {ids.shape}")
        if len(ids) and (ids.min() < np.iinfo(np.int32).min or ids.max() > np.iinfo(np.int32).max):
            raise ValueError("encode_pcd hit_ids must fit int32")
        columns.append(ids.astype(np.int32))
        fields.append(HIT_ID_FIELD)
        types.append(np.int32)
    cloud = pypcd4.PointCloud.from_points(columns, fields, types)
    buf = io.BytesIO()
    cloud.save(buf, encoding=pypcd4.Encoding(encoding))
    return buf.getvalue()
