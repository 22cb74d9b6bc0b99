"""Feature codecs: how an INTERMEDIATE message's BEV map ``(C, H, W)`` is packed for the link.

Each codec turns a float32 map into bytes and back, and says how many bytes that takes before
encoding (the env prices a route without building the bytes). What the ego fuses is the decoded
map, so a lossy codec costs AP as well as saving bytes; :meth:`Codec.roundtrip` gives that map
and the payload size at once, and equals ``decode(encode(...))`` bit for bit (tested).

* :class:`Dense`: float32, ``4 C H W`` bytes (the 64 x 120 x 120 map of ``pp-d0-s0``: 3,686,400).
* :class:`Float16`: IEEE half precision, ``2 C H W`` bytes.
* :class:`Int8`: 8-bit affine quantisation per channel (a float32 offset and scale per channel,
  then one byte per value): ``8 C + C H W`` bytes; the error per value is at most half a step,
  ``(max - min) / 510`` of its channel.
* :class:`Sparse`: Where2comm's selection: only the cells whose confidence (the sender's own
  head's, passed in) exceeds ``threshold`` are sent, all their channels, with their index (a
  bitmask or a list of cell numbers, whichever is smaller); the others decode as 0.

Wire layouts are little-endian and documented per codec. Payloads read from outside are untrusted:
:meth:`Codec.decode` checks every length against the declared shape before it allocates.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

__all__ = ["CODECS", "MAX_FEATURE_ELEMENTS", "ROUTE_CODECS", "Codec", "CodecError", "Dense", "Float16", "Int8", "Sparse",
           "codec_from_spec", "make_codec"]

MAX_FEATURE_ELEMENTS = 2**28
"""The largest map a payload may declare (C x H x W values: 1 GiB as float32, some 70 times the
zoo's largest map), checked before anything is allocated when decoding."""


class CodecError(ValueError):
    """A payload that does not match its codec's layout or its declared shape (one line, naming both)."""


Shape = tuple[int, int, int]


def _check_shape(shape: Shape) -> tuple[int, int, int]:
    """``(C, H, W)`` of positive ints whose product is bounded (:data:`MAX_FEATURE_ELEMENTS`)."""
    if len(shape) != 3 or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s > 0 for s in shape):
        raise CodecError(f"feature shape must be three positive ints (C, H, W); got {shape!r}")
    c, h, w = (int(s) for s in shape)
    if c * h * w > MAX_FEATURE_ELEMENTS:
        raise CodecError(f"feature shape {shape} holds {c * h * w} values, over the bound of {MAX_FEATURE_ELEMENTS}")
    return c, h, w


def _as_array(features: torch.Tensor | np.ndarray) -> np.ndarray:
    """The map as a finite float32 ``(C, H, W)`` numpy array (a view of a CPU tensor, no copy)."""
    x = features.detach().cpu().numpy() if isinstance(features, torch.Tensor) else np.asarray(features)
    if x.ndim != 3 or x.dtype != np.float32:
        raise CodecError(f"features must be a float32 (C, H, W) map; got {x.dtype} of shape {x.shape}")
    if not np.isfinite(x).all():
        raise CodecError("features hold a NaN or an infinity: a codec encodes finite maps only")
    return x


def _expect(payload: bytes, size: int, what: str) -> None:
    """``CodecError`` unless ``payload`` is exactly ``size`` bytes."""
    if len(payload) != size:
        raise CodecError(f"{what} payload is {len(payload)} bytes; its shape needs {size}")


def _finite(x: np.ndarray, what: str) -> np.ndarray:
    """``x`` if every value is finite (a payload from outside may hold NaN or infinity bit patterns)."""
    if not np.isfinite(x).all():
        raise CodecError(f"{what} payload decodes to a NaN or an infinity")
    return x


def _fits_float16(x: np.ndarray, values: str) -> None:
    """``CodecError`` if ``values`` is float16 and a value of ``x`` is over float16's range (never clipped)."""
    if values == "float16" and x.size and float(np.abs(x).max()) > float(np.finfo(np.float16).max):
        raise CodecError(f"fp16: a feature of magnitude {float(np.abs(x).max()):.4g} is over float16's 65504")


class Codec:
    """A feature codec: ``payload_bytes``, ``encode``, ``decode`` and ``roundtrip`` of a ``(C, H, W)`` map."""

    name: ClassVar[str]
    wire_id: ClassVar[int]  # the codec's number in a message header (:mod:`hydra_env.comm.wire`)
    needs_confidence: ClassVar[bool] = False

    def payload_bytes(self, shape: Shape, kept: int | None = None) -> int:
        """Bytes of the payload of a map of ``shape`` (``kept``: cells sent, for :class:`Sparse`)."""
        raise NotImplementedError

    def size_of(self, shape: Shape, confidence: np.ndarray | None = None) -> int:
        """Bytes of the payload of a map of ``shape`` sent with ``confidence``, without encoding it
        (what a link prices: equal to :meth:`roundtrip`'s size, tested); only :class:`Sparse` reads
        ``confidence``."""
        return self.payload_bytes(shape)

    def encode(self, features: torch.Tensor | np.ndarray, confidence: np.ndarray | None = None) -> bytes:
        """The payload of ``features`` (``confidence``: ``(H, W)``, for :class:`Sparse`)."""
        raise NotImplementedError

    def decode(self, payload: bytes, shape: Shape) -> np.ndarray:
        """The float32 map of ``shape`` that ``payload`` encodes (:class:`CodecError` if it does not fit)."""
        raise NotImplementedError

    def roundtrip(self, features: torch.Tensor, confidence: np.ndarray | None = None) -> tuple[torch.Tensor, int]:
        """What the receiver decodes from ``features`` sent through this codec, and the payload's bytes."""
        payload = self.encode(features, confidence)
        decoded = self.decode(payload, tuple(features.shape))  # type: ignore[arg-type]
        return torch.from_numpy(decoded), len(payload)


@dataclass(frozen=True)
class Dense(Codec):
    """float32 as computed: lossless, ``4 C H W`` bytes (layout: the values, C-major)."""

    name: ClassVar[str] = "dense"
    wire_id: ClassVar[int] = 1

    def payload_bytes(self, shape: Shape, kept: int | None = None) -> int:
        c, h, w = _check_shape(shape)
        return 4 * c * h * w

    def encode(self, features: torch.Tensor | np.ndarray, confidence: np.ndarray | None = None) -> bytes:
        return _as_array(features).astype("<f4", copy=False).tobytes()

    def decode(self, payload: bytes, shape: Shape) -> np.ndarray:
        _expect(payload, self.payload_bytes(shape), self.name)
        return _finite(np.frombuffer(payload, dtype="<f4").astype(np.float32).reshape(shape), self.name)

    def roundtrip(self, features: torch.Tensor, confidence: np.ndarray | None = None) -> tuple[torch.Tensor, int]:
        """The map itself (lossless, nothing copied) and its ``4 C H W`` bytes."""
        return features, self.payload_bytes(tuple(features.shape))  # type: ignore[arg-type]


@dataclass(frozen=True)
class Float16(Codec):
    """IEEE half precision, ``2 C H W`` bytes (values over 65504 in magnitude are refused, not clipped)."""

    name: ClassVar[str] = "fp16"
    wire_id: ClassVar[int] = 2

    def payload_bytes(self, shape: Shape, kept: int | None = None) -> int:
        c, h, w = _check_shape(shape)
        return 2 * c * h * w

    def encode(self, features: torch.Tensor | np.ndarray, confidence: np.ndarray | None = None) -> bytes:
        x = _as_array(features)
        _fits_float16(x, "float16")
        return x.astype("<f2").tobytes()

    def decode(self, payload: bytes, shape: Shape) -> np.ndarray:
        _expect(payload, self.payload_bytes(shape), self.name)
        return _finite(np.frombuffer(payload, dtype="<f2").astype(np.float32).reshape(shape), self.name)


@dataclass(frozen=True)
class Int8(Codec):
    """8-bit affine quantisation per channel: ``x ~ lo_c + q * step_c``, ``q`` in 0..255.

    Layout: ``lo`` (C float32), ``step`` (C float32), then ``q`` (C H W uint8, C-major), so
    ``8 C + C H W`` bytes. ``step_c = (max_c - min_c) / 255`` (1 for a constant channel, which then
    decodes exactly); each value is off by at most ``step_c / 2`` (float32 rounding aside)."""

    name: ClassVar[str] = "int8"
    wire_id: ClassVar[int] = 3

    def payload_bytes(self, shape: Shape, kept: int | None = None) -> int:
        c, h, w = _check_shape(shape)
        return 8 * c + c * h * w

    @staticmethod
    def quantise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lo, step, q)`` of a float32 ``(C, H, W)`` map."""
        flat = x.reshape(len(x), -1)
        lo = flat.min(axis=1)
        step = ((flat.max(axis=1) - lo) / np.float32(255.0)).astype(np.float32)
        step[step == 0] = 1.0
        q = np.rint((flat - lo[:, None]) / step[:, None])
        return lo, step, np.clip(q, 0, 255).astype(np.uint8).reshape(x.shape)

    @staticmethod
    def dequantise(lo: np.ndarray, step: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The float32 map ``lo_c + q * step_c``."""
        return (lo[:, None, None] + q.astype(np.float32) * step[:, None, None]).astype(np.float32)

    def encode(self, features: torch.Tensor | np.ndarray, confidence: np.ndarray | None = None) -> bytes:
        lo, step, q = self.quantise(_as_array(features))
        return lo.astype("<f4").tobytes() + step.astype("<f4").tobytes() + q.tobytes()

    def decode(self, payload: bytes, shape: Shape) -> np.ndarray:
        c, h, w = _check_shape(shape)
        _expect(payload, self.payload_bytes(shape), self.name)
        lo = np.frombuffer(payload, dtype="<f4", count=c).astype(np.float32)
        step = np.frombuffer(payload, dtype="<f4", count=c, offset=4 * c).astype(np.float32)
        if not (np.isfinite(lo).all() and np.isfinite(step).all() and (step > 0).all()):
            raise CodecError("int8 payload: a channel's offset or step is not finite, or a step is not > 0")
        q = np.frombuffer(payload, dtype=np.uint8, offset=8 * c).reshape(c, h, w)
        return self.dequantise(lo, step, q)

    def roundtrip(self, features: torch.Tensor, confidence: np.ndarray | None = None) -> tuple[torch.Tensor, int]:
        x = _as_array(features)
        return torch.from_numpy(self.dequantise(*self.quantise(x))), self.payload_bytes(x.shape)


_BITMASK, _LIST = 0, 1
_SPARSE_HEAD = struct.Struct("<BI")  # index kind, kept cells


@dataclass(frozen=True)
class Sparse(Codec):
    """Where2comm's spatial selection: the cells whose confidence exceeds ``threshold``, all channels.

    Layout: a 5-byte head (u8 index kind: 0 bitmask, 1 list; u32 kept cells ``n``), the index
    (a bitmask of ``ceil(H W / 8)`` bytes, cells row-major, or ``n`` cell numbers as u16 when
    ``H W <= 65536`` else u32, whichever is smaller; a tie takes the bitmask), then the kept cells'
    values, ``n x C`` (cell-major) as float32 or, with ``values="float16"``, float16. Unsent cells
    decode as 0. ``threshold`` defaults to Where2comm's ``thre`` (0.01)."""

    threshold: float = 0.01
    values: str = "float32"
    name: ClassVar[str] = "sparse"
    wire_id: ClassVar[int] = 4
    needs_confidence: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, (int, float)) or not math.isfinite(self.threshold):
            raise ValueError(f"Sparse.threshold must be a finite number; got {self.threshold!r}")
        if self.values not in ("float32", "float16"):
            raise ValueError(f"Sparse.values must be 'float32' or 'float16'; got {self.values!r}")

    @property
    def _value_bytes(self) -> int:
        return 4 if self.values == "float32" else 2

    @staticmethod
    def index_bytes(cells: int, kept: int) -> tuple[int, int]:
        """``(kind, bytes)`` of the smaller index of ``kept`` of ``cells`` cells (a tie: the bitmask)."""
        bitmask = (cells + 7) // 8
        listed = kept * (2 if cells <= 65536 else 4)
        return (_LIST, listed) if listed < bitmask else (_BITMASK, bitmask)

    def payload_bytes(self, shape: Shape, kept: int | None = None) -> int:
        c, h, w = _check_shape(shape)
        if kept is None or isinstance(kept, bool) or not 0 <= kept <= h * w:
            raise CodecError(f"sparse: kept cells must be an int in [0, {h * w}]; got {kept!r}")
        return _SPARSE_HEAD.size + self.index_bytes(h * w, kept)[1] + kept * c * self._value_bytes

    def mask(self, confidence: np.ndarray | None, shape: Shape) -> np.ndarray:
        """The ``(H, W)`` cells sent: ``confidence > threshold``."""
        c, h, w = _check_shape(shape)
        if confidence is None:
            raise CodecError("sparse: needs the sender's (H, W) confidence map to choose its cells")
        conf = np.asarray(confidence)
        if conf.shape != (h, w):
            raise CodecError(f"sparse: confidence of shape {conf.shape} does not match the map's grid {(h, w)}")
        return conf > self.threshold

    def size_of(self, shape: Shape, confidence: np.ndarray | None = None) -> int:
        """The payload's bytes: the cells ``confidence`` keeps (:meth:`mask`), counted, not encoded."""
        return self.payload_bytes(shape, int(np.count_nonzero(self.mask(confidence, shape))))

    def encode(self, features: torch.Tensor | np.ndarray, confidence: np.ndarray | None = None) -> bytes:
        x = _as_array(features)
        keep = self.mask(confidence, x.shape).reshape(-1)
        cells = np.flatnonzero(keep)
        kind, _ = self.index_bytes(keep.size, len(cells))
        if kind == _BITMASK:
            index = np.packbits(keep, bitorder="little").tobytes()
        else:
            index = cells.astype("<u2" if keep.size <= 65536 else "<u4").tobytes()
        values = x.reshape(len(x), -1)[:, cells].T  # (n, C), cell-major
        dtype = "<f4" if self.values == "float32" else "<f2"
        _fits_float16(values, self.values)
        return _SPARSE_HEAD.pack(kind, len(cells)) + index + np.ascontiguousarray(values).astype(dtype).tobytes()

    def decode(self, payload: bytes, shape: Shape) -> np.ndarray:
        c, h, w = _check_shape(shape)
        if len(payload) < _SPARSE_HEAD.size:
            raise CodecError(f"sparse payload is {len(payload)} bytes, shorter than its {_SPARSE_HEAD.size}-byte head")
        kind, kept = _SPARSE_HEAD.unpack_from(payload)
        if kind not in (_BITMASK, _LIST) or kept > h * w:
            raise CodecError(f"sparse payload: index kind {kind} / {kept} kept cells do not fit a {h} x {w} grid")
        expected_kind, index_size = self.index_bytes(h * w, kept)
        if kind != expected_kind:
            raise CodecError(f"sparse payload: index kind {kind} is not the smaller one ({expected_kind}) for {kept} cells")
        _expect(payload, self.payload_bytes(shape, kept), self.name)
        index = payload[_SPARSE_HEAD.size:_SPARSE_HEAD.size + index_size]
        if kind == _BITMASK:
            cells = np.flatnonzero(np.unpackbits(np.frombuffer(index, np.uint8), count=h * w, bitorder="little"))
        else:
            cells = np.frombuffer(index, dtype="<u2" if h * w <= 65536 else "<u4").astype(np.int64)
        if len(cells) != kept or (kept and (cells.max() >= h * w or np.any(np.diff(cells) <= 0))):
            raise CodecError(f"sparse payload: its index does not name {kept} distinct cells in order")
        dtype = "<f4" if self.values == "float32" else "<f2"
        values = _finite(np.frombuffer(payload, dtype=dtype, offset=_SPARSE_HEAD.size + index_size).reshape(kept, c),
                         self.name)
        out = np.zeros((c, h * w), dtype=np.float32)
        out[:, cells] = values.T
        return out.reshape(c, h, w)

    def roundtrip(self, features: torch.Tensor, confidence: np.ndarray | None = None) -> tuple[torch.Tensor, int]:
        x = _as_array(features)
        keep = self.mask(confidence, x.shape)
        out = np.where(keep[None], x, np.float32(0.0))
        _fits_float16(out, self.values)
        if self.values == "float16":
            out = out.astype(np.float16).astype(np.float32)
        return torch.from_numpy(np.ascontiguousarray(out, dtype=np.float32)), self.payload_bytes(x.shape, int(keep.sum()))


CODECS: dict[str, type[Codec]] = {cls.name: cls for cls in (Dense, Float16, Int8, Sparse)}
"""Codec name -> class (``Sparse`` takes ``threshold`` and ``values``; the others take nothing)."""


ROUTE_CODECS: tuple[str, ...] = ("fp16", "int8", "sparse", "learned", "codebook")
"""Codecs an extra INTERMEDIATE route may use (``EnvConfig.feature_codecs``; dense is route 2 itself;
the learned two live in :mod:`hydra_env.comm.learned`, which registers them in :data:`CODECS`)."""

_SPEC_ARGUMENT = {"sparse": ("threshold", r"0?\.[0-9]{1,6}|0", float), "learned": ("ratio", r"[1-9][0-9]{0,2}", int),
                  "codebook": ("codewords", r"[1-9][0-9]{0,5}", int)}
"""Codec -> (its option, the spec argument's pattern, its type) for ``name@arg`` specs."""


def codec_from_spec(spec: str) -> Codec:
    """The codec a spec names: ``"fp16"``, ``"int8"``, ``"sparse"`` (Where2comm's threshold 0.01) or
    ``"sparse@T"`` (threshold ``T``, a plain decimal in [0, 1)), ``"learned"`` / ``"learned@R"`` (the
    learned compressor, channel ratio ``R``, default 4) or ``"codebook"`` / ``"codebook@K"`` (``K``
    codewords, default 256); ``ValueError`` naming the spec else."""
    name, sep, arg = spec.partition("@") if isinstance(spec, str) else ("", "", "")
    if name not in ROUTE_CODECS or name not in CODECS or (sep and name not in _SPEC_ARGUMENT):
        raise ValueError(f"feature codec spec {spec!r} is not one of {list(ROUTE_CODECS)} or "
                         "'sparse@T', 'learned@R', 'codebook@K'")
    if not sep:
        return make_codec(name)
    option, pattern, kind = _SPEC_ARGUMENT[name]
    if not re.fullmatch(pattern, arg):
        what = "a decimal in [0, 1) such as 0.05" if name == "sparse" else "a positive integer such as " + (
            "4" if name == "learned" else "256")
        raise ValueError(f"feature codec spec {spec!r}: the {option} must be {what}")
    return make_codec(name, **{option: kind(arg)})


def make_codec(name: str, **options: object) -> Codec:
    """The codec ``name`` (one of :data:`CODECS`) with ``options`` (``ValueError`` naming a bad one)."""
    if name not in CODECS:
        raise ValueError(f"unknown feature codec {name!r}; known: {sorted(CODECS)}")
    try:
        return CODECS[name](**options)  # type: ignore[arg-type]
    except TypeError as exc:
        raise ValueError(f"feature codec {name!r}: bad options {sorted(options)} ({exc})") from None
