"""A small pure-PyTorch sparse 3D convolution library (CPU, autograd, no custom ops).

Voxelised LiDAR is ~0.1-1 % occupied, so dense ``conv3d`` wastes almost all of its work; this
module evaluates convolutions only where they can be non-zero, in the style of spconv:

* :class:`SparseTensor` - active sites ``coords`` ``(N, 4)`` int64 as ``(batch, z, y, x)``, sorted
  by their linear key (lexicographic ``b, z, y, x``) and unique, with ``features`` ``(N, C)``;
  :meth:`SparseTensor.to_dense` / :meth:`SparseTensor.to_bev` (height compression).
* :class:`SubMConv3d` - submanifold convolution: output sites = input sites; equals
  ``F.conv3d(dense, w, padding=k // 2)`` read at the input sites.
* :class:`SparseConv3d` - regular (strided) sparse convolution: output sites are every site a dense
  ``F.conv3d(dense, w, stride=s, padding=p)`` can make non-zero, i.e. every ``o`` with
  ``o * s = i + p - k`` for an active input ``i`` and a kernel offset ``k``; equals the dense conv
  there (and the dense conv is exactly zero elsewhere, as these convs have no bias).
* :class:`SparseConvBNReLU` / :class:`SparseBatchNormReLU` - BatchNorm1d + ReLU on the feature
  rows (folded into the conv in eval); :class:`ConvBNReLU2d` the same for the dense BEV convs.
* :func:`voxelize` - crop a batch of point clouds to a :class:`BEVGrid` and assign voxels.

How a convolution runs: a *rulebook* lists ``(input row, output row)`` pairs per kernel offset.
Neighbours are found by linear keys, either in a dense int32 table (a reused scratch buffer, when
the key volume is small enough) or by ``torch.searchsorted`` over the sorted keys. Per offset, one
matmul runs on that offset's gathered input rows and ``index_add`` accumulates the outputs.
Submanifold rulebooks depend only on the sites, so they are cached on the tensor and shared by
every submanifold conv of the same kernel size at that resolution. Everything is vectorised (no
Python loop over sites or points; the only loop is over the <= 27 kernel offsets).
"""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hydra_env.perception.grid import BEVGrid, crop_to_range

__all__ = [
    "ConvBNReLU2d",
    "Rulebook",
    "SparseBatchNormReLU",
    "SparseConv3d",
    "SparseConvBNReLU",
    "SparseTensor",
    "SubMConv3d",
    "Voxels",
    "batch_norm_rows",
    "block_conv_transpose2d",
    "bn_scale_shift",
    "conv_output_shape",
    "dense_weight",
    "release_scratch_memory",
    "sparse_conv3d",
    "submanifold_conv3d",
    "voxelize",
]

Triple = tuple[int, int, int]

DENSE_TABLE_LIMIT: int = 1 << 25
"""Largest key volume (entries) for which keys are looked up in a dense int32 table (128 MiB, kept
between calls); above it keys are sorted / binary-searched instead (slower)."""


def _triple(v: int | Sequence[int]) -> Triple:
    """``v`` as a ``(z, y, x)`` triple (an int applies to all three axes)."""
    if isinstance(v, int):
        return (v, v, v)
    t = tuple(int(a) for a in v)
    if len(t) != 3:
        raise ValueError(f"expected an int or 3 ints; got {v!r}")
    return t  # type: ignore[return-value]


def _linear_keys(b: Tensor, z: Tensor, y: Tensor, x: Tensor, shape: Triple) -> Tensor:
    """Linear key ``((b * D + z) * H + y) * W + x`` (int64); order = lexicographic (b, z, y, x)."""
    d, h, w = shape
    return ((b * d + z) * h + y) * w + x


def _strides(shape: Triple) -> Tensor:
    """``(4,)`` multipliers of ``(b, z, y, x)`` in the linear key of a ``(B, D, H, W)`` volume."""
    d, h, w = shape
    return torch.tensor([d * h * w, h * w, w, 1])


def _coord_keys(coords: Tensor, shape: Triple, offset: Sequence[int] = (0, 0, 0)) -> Tensor:
    """Linear keys of ``(N, 4)`` coords (shifted by ``offset`` in z, y, x) in a ``shape`` volume."""
    shifted = coords if not any(offset) else coords + torch.tensor([0, *offset])
    return (shifted * _strides(shape)).sum(dim=1)


def _decode_keys(keys: Tensor, shape: Triple) -> Tensor:
    """Inverse of :func:`_linear_keys`: ``(N, 4)`` coords ``(b, z, y, x)``."""
    d, h, w = shape
    mods = torch.tensor([torch.iinfo(torch.int64).max, d, h, w])
    return torch.div(keys[:, None], _strides(shape), rounding_mode="floor") % mods


class _ScratchTable:
    """A reusable int32 key -> row table, all -1 between uses.

    A fresh ``torch.full`` of a multi-MB volume per conv costs more than the conv's lookups; this
    buffer is filled once (and kept: 16 MiB for one SECOND scan, up to ``DENSE_TABLE_LIMIT``
    entries), and every user writes only its keys and resets exactly those keys afterwards
    (:meth:`borrow`). A lock keeps threads apart; nested use in one thread is an error.
    """

    def __init__(self) -> None:
        self._buf = torch.empty(0, dtype=torch.int32)
        self._lock = threading.RLock()
        self._depth = 0

    @contextmanager
    def borrow(self, volume: int) -> Iterator[Tensor]:
        """A ``(volume,)`` all -1 table; whatever the caller wrote must be reset via :meth:`clear`."""
        with self._lock:
            if self._depth:
                raise RuntimeError("the sparse scratch table is already in use by this thread (nested borrow)")
            self._depth += 1
            try:
                if len(self._buf) < volume:
                    self._buf = torch.full((volume,), -1, dtype=torch.int32)
                yield self._buf[:volume]
            finally:
                self._depth -= 1

    @staticmethod
    def clear(table: Tensor, keys: Tensor) -> None:
        """Reset the entries a user wrote (restores the all -1 invariant)."""
        table[keys] = -1

    def release_memory(self) -> None:
        """Free the buffer (it is re-made on the next use)."""
        with self._lock:
            self._buf = torch.empty(0, dtype=torch.int32)


_SCRATCH = _ScratchTable()


def release_scratch_memory() -> None:
    """Free the neighbour-lookup table kept between convs (16 MiB per SECOND scan in the batch)."""
    _SCRATCH.release_memory()


def _lookup_rows(keys: Tensor, query: Tensor, volume: int) -> Tensor:
    """Row in ``keys`` (sorted, unique, in ``[0, volume)``) of each ``query`` key, -1 where absent.

    Dense scratch table when ``volume <= DENSE_TABLE_LIMIT`` (one gather per query, int32), else a
    binary search over ``keys`` (int64).
    """
    if volume <= DENSE_TABLE_LIMIT:
        with _SCRATCH.borrow(volume) as table:
            try:
                table[keys] = torch.arange(len(keys), dtype=torch.int32)
                return table[query]
            finally:
                _SCRATCH.clear(table, keys)
    if len(keys) == 0:
        return torch.full_like(query, -1)
    pos = torch.searchsorted(keys, query).clamp_(max=len(keys) - 1)
    return torch.where(keys[pos] == query, pos, torch.full_like(pos, -1))


class SparseTensor:
    """Active sites of a ``(B, C, D, H, W)`` volume: coords ``(N, 4)`` (b, z, y, x), features ``(N, C)``.

    Invariant: coords are unique and sorted by linear key (as :func:`voxelize`, :meth:`from_dense`
    and the convolutions produce them). ``cache`` holds rulebooks for these sites; it is shared by
    tensors made with :meth:`replace_features` (same sites) and dropped when sites change.
    """

    def __init__(self, coords: Tensor, features: Tensor, spatial_shape: Sequence[int], batch_size: int,
                 cache: dict[object, object] | None = None) -> None:
        if coords.ndim != 2 or coords.shape[1] != 4 or features.ndim != 2 or len(features) != len(coords):
            raise ValueError(f"SparseTensor needs coords (N, 4) and features (N, C); got {tuple(coords.shape)}, "
                             f"{tuple(features.shape)}")
        self.coords = coords.long()
        self.features = features
        self.spatial_shape: Triple = _triple(tuple(spatial_shape))
        self.batch_size = int(batch_size)
        self.cache: dict[object, object] = {} if cache is None else cache

    def __len__(self) -> int:
        return int(len(self.coords))

    @property
    def num_channels(self) -> int:
        return int(self.features.shape[1])

    def replace_features(self, features: Tensor) -> SparseTensor:
        """The same sites (and rulebook cache) with new features ``(N, C')``."""
        return SparseTensor(self.coords, features, self.spatial_shape, self.batch_size, self.cache)

    def keys(self) -> Tensor:
        """Linear keys of the sites in the unpadded volume ``(B, D, H, W)``."""
        return _coord_keys(self.coords, self.spatial_shape)

    def to_dense(self) -> Tensor:
        """The dense ``(B, C, D, H, W)`` tensor (zeros off the sites); differentiable in features.

        Written channel-first (``index_copy`` of the transposed features along the spatial axis), so
        for one sample no permuted copy of the whole volume is needed.
        """
        b, c, (d, h, w) = self.batch_size, self.num_channels, self.spatial_shape
        flat = self.features.new_zeros(c, b * d * h * w)
        flat = flat.index_copy(1, self.keys(), self.features.t().contiguous())
        dense = flat.view(c, b, d, h, w).transpose(0, 1)
        return dense if b == 1 else dense.contiguous()

    def to_bev(self, out: Tensor | None = None) -> Tensor:
        """Height compression: dense ``(B, C * D, H, W)`` with channel ``c * D + z`` (as SECOND).

        ``out``: a zero-filled ``(B, C * D, H, W)`` tensor or view to write into (no autograd),
        e.g. a channel slice of a larger map, saving a buffer and a copy.
        """
        b, c, (d, h, w) = self.batch_size, self.num_channels, self.spatial_shape
        if out is None:
            return self.to_dense().reshape(b, c * d, h, w)
        if out.shape != (b, c * d, h, w):
            raise ValueError(f"to_bev(out=...) needs shape {(b, c * d, h, w)}; got {tuple(out.shape)}")
        q = self.coords
        out.view(b, c, d, h, w).permute(0, 2, 3, 4, 1)[q[:, 0], q[:, 1], q[:, 2], q[:, 3]] = self.features
        return out

    @classmethod
    def from_dense(cls, dense: Tensor) -> SparseTensor:
        """Sites where any channel of ``dense`` ``(B, C, D, H, W)`` is non-zero (for tests)."""
        if dense.ndim != 5:
            raise ValueError(f"from_dense needs (B, C, D, H, W); got {tuple(dense.shape)}")
        coords = (dense != 0).any(dim=1).nonzero()
        feats = dense.permute(0, 2, 3, 4, 1)[coords[:, 0], coords[:, 1], coords[:, 2], coords[:, 3]]
        return cls(coords, feats, dense.shape[2:], dense.shape[0])


@dataclass(frozen=True)
class Rulebook:
    """Pairs ``(in_idx[j], out_idx[j])`` in groups: group ``g`` has ``counts[g]`` consecutive pairs,
    all for weight row (kernel offset) ``offsets[g]``, numbered ``k = (kz * Ky + ky) * Kx + kx``.

    ``skip`` is an offset whose pairs are the identity (submanifold centre), left out of the pairs
    and applied as one plain matmul over all rows.
    """

    in_idx: Tensor
    out_idx: Tensor
    counts: tuple[int, ...]
    offsets: tuple[int, ...]
    num_out: int
    skip: int | None = None


def _kernel_offsets(kernel: Triple) -> Tensor:
    """``(K, 3)`` offsets ``(kz, ky, kx)`` in weight-row order."""
    return torch.tensor(list(itertools.product(*(range(k) for k in kernel))), dtype=torch.int64).view(-1, 3)


def submanifold_rulebook(x: SparseTensor, kernel: Triple) -> Rulebook:
    """Rulebook of a submanifold conv (odd ``kernel``, centred) on the sites of ``x``; cached on ``x``.

    Keys live in a volume padded by the kernel radius, so neighbour key = key + constant per offset
    and out-of-range neighbours fall into the (empty) padding: no bounds checks. Only the first
    half of the offsets is looked up: a pair ``(i -> o)`` at offset ``k`` is the pair ``(o -> i)``
    at the mirrored offset ``K - 1 - k``.
    """
    if any(k % 2 == 0 for k in kernel):
        raise ValueError(f"submanifold conv needs odd kernel sizes; got {kernel}")
    cache_key = ("subm", kernel)
    hit = x.cache.get(cache_key)
    if isinstance(hit, Rulebook):
        return hit
    r = tuple(k // 2 for k in kernel)
    pshape = tuple(s + 2 * ri for s, ri in zip(x.spatial_shape, r))
    c = x.coords
    n = len(x)
    keys = _coord_keys(c, pshape, r)  # type: ignore[arg-type]
    num_k = math.prod(kernel)
    half = num_k // 2  # offsets 0 .. half-1; ``half`` is the centre
    off = _kernel_offsets(kernel)[:half] - torch.tensor(r)
    deltas = (off[:, 0] * pshape[1] + off[:, 1]) * pshape[2] + off[:, 2]  # (half,)
    # (half, N): the input row feeding output row n at offset k, -1 where that neighbour is empty
    in_rows = _lookup_rows(keys, keys[None, :] + deltas[:, None], x.batch_size * math.prod(pshape))
    valid = in_rows >= 0
    flat = valid.view(-1).nonzero().squeeze(1)  # offset-major
    src = in_rows.view(-1)[flat].long()
    dst = flat % n if n else flat
    counts = tuple(valid.sum(dim=1).tolist())
    rb = Rulebook(torch.cat([src, dst]), torch.cat([dst, src]), counts + counts,
                  tuple(range(half)) + tuple(num_k - 1 - k for k in range(half)), n, half)
    x.cache[cache_key] = rb
    return rb


def conv_output_shape(shape: Triple, kernel: Triple, stride: Triple, padding: Triple) -> Triple:
    """Spatial shape of a conv output, as ``F.conv3d``: ``(S + 2p - k) // s + 1`` per axis."""
    out = tuple((s + 2 * p - k) // st + 1 for s, k, st, p in zip(shape, kernel, stride, padding))
    if any(o < 1 for o in out):
        raise ValueError(f"conv of kernel {kernel}, stride {stride}, padding {padding} empties shape {shape}")
    return out  # type: ignore[return-value]


def strided_rulebook(x: SparseTensor, kernel: Triple, stride: Triple, padding: Triple
                     ) -> tuple[Rulebook, Tensor, Triple]:
    """Rulebook, output coords and output shape of a regular sparse conv (cached on ``x``).

    For input site ``i`` and kernel offset ``k`` the output is ``o = (i + p - k) / s`` when that is
    an integer inside the output shape. Output sites = the distinct such ``o``. Kernels equal to
    their stride (non-overlapping blocks: one pair per input) take :func:`_block_pairs`.
    """
    cache_key = ("conv", kernel, stride, padding)
    hit = x.cache.get(cache_key)
    if isinstance(hit, tuple):
        return hit  # type: ignore[return-value]
    out_shape = conv_output_shape(x.spatial_shape, kernel, stride, padding)
    if kernel == stride:
        k_idx, n_idx, out_keys = _block_pairs(x, kernel, padding, out_shape)
    else:
        k_idx, n_idx, out_keys = _overlapping_pairs(x, kernel, stride, padding, out_shape)
    uniq, out_idx = torch.unique(out_keys, sorted=True, return_inverse=True)
    num_k = math.prod(kernel)
    counts = tuple(torch.bincount(k_idx, minlength=num_k).tolist())
    rb = Rulebook(n_idx, out_idx, counts, tuple(range(num_k)), len(uniq))
    result = (rb, _decode_keys(uniq, out_shape), out_shape)
    x.cache[cache_key] = result
    return result


def _block_pairs(x: SparseTensor, kernel: Triple, padding: Triple, out_shape: Triple
                 ) -> tuple[Tensor, Tensor, Tensor]:
    """Pairs ``(offset, input row, output key)``, grouped by offset, of a conv whose kernel equals
    its stride: each input lies in exactly one block, ``o = (i + p) // s`` at offset ``(i + p) % s``
    (dropped when ``o`` is past the output)."""
    c = x.coords
    k = torch.tensor(kernel)
    shifted = c[:, 1:] + torch.tensor(padding)
    o = torch.div(shifted, k, rounding_mode="floor")  # (N, 3) output coords
    offset = ((shifted - o * k) * torch.tensor([kernel[1] * kernel[2], kernel[2], 1])).sum(dim=1)
    inside = (o < torch.tensor(out_shape)).all(dim=1)
    keys = c[:, 0] * math.prod(out_shape) + (o * _strides(out_shape)[1:]).sum(dim=1)
    if not bool(inside.all()):
        n_idx = inside.nonzero().squeeze(1)
        offset, keys = offset[n_idx], keys[n_idx]
    else:
        n_idx = torch.arange(len(c))
    offset, order = torch.sort(offset, stable=True)  # group the pairs by offset (inputs stay in order)
    return offset, n_idx[order], keys[order]


def _overlapping_pairs(x: SparseTensor, kernel: Triple, stride: Triple, padding: Triple, out_shape: Triple
                       ) -> tuple[Tensor, Tensor, Tensor]:
    """Pairs ``(offset, input row, output key)``, grouped by offset, of a general strided conv: a
    ``(K, N)`` validity mask built by broadcasting three per-axis ``(K_axis, N)`` masks (divisible
    by the stride, inside the output), read out offset-major."""
    axes_o, axes_ok = [], []
    for axis in range(3):
        num = x.coords[:, 1 + axis][None, :] + padding[axis] - torch.arange(kernel[axis])[:, None]  # (k, N)
        o = torch.div(num, stride[axis], rounding_mode="floor")
        axes_o.append(o)
        axes_ok.append((num - o * stride[axis] == 0) & (o >= 0) & (o < out_shape[axis]))
    kz, ky, kx = kernel
    n = len(x)
    valid = axes_ok[0].view(kz, 1, 1, n) & axes_ok[1].view(1, ky, 1, n) & axes_ok[2].view(1, 1, kx, n)
    valid = valid.view(kz * ky * kx, n)
    k_idx, n_idx = valid.nonzero(as_tuple=True)
    kzi = torch.div(k_idx, ky * kx, rounding_mode="floor")
    kyi = torch.div(k_idx, kx, rounding_mode="floor") % ky
    kxi = k_idx % kx
    out_keys = _linear_keys(x.coords[n_idx, 0], axes_o[0][kzi, n_idx], axes_o[1][kyi, n_idx],
                            axes_o[2][kxi, n_idx], out_shape)
    return k_idx, n_idx, out_keys


GATHER_ALL_LIMIT: int = 1 << 18
"""Up to this many floats (pairs x channels) :func:`apply_rulebook` gathers all pairs at once (fewest
ops); above it, it loops over offsets so every intermediate stays small (cache-resident, and no
page-faulting multi-MB allocations, which made the one-shot version 4x slower at 64 channels)."""


def apply_rulebook(features: Tensor, weight: Tensor, rb: Rulebook, bias: Tensor | None = None) -> Tensor:
    """``out[o] = bias + sum over pairs (i, o, k) of features[i] @ weight[k]``, ``(num_out, C_out)``.

    Per offset: gather its pairs' input rows, one matmul, ``index_add`` into the output.
    """
    c_in, c_out = weight.shape[1], weight.shape[2]
    if rb.skip is not None:
        out = features @ weight[rb.skip] if bias is None else torch.addmm(bias, features, weight[rb.skip])
    elif bias is None:
        out = features.new_zeros(rb.num_out, c_out)
    else:
        out = bias.expand(rb.num_out, c_out).clone()
    num_pairs = len(rb.in_idx)
    if num_pairs == 0:
        return out
    counts = list(rb.counts)
    if num_pairs * max(c_in, c_out) <= GATHER_ALL_LIMIT:
        gathered = features.index_select(0, rb.in_idx)
        parts = [chunk @ weight[k] for k, chunk in zip(rb.offsets, gathered.split(counts)) if len(chunk)]
        return out.index_add_(0, rb.out_idx, torch.cat(parts) if len(parts) > 1 else parts[0])
    for k, src, dst in zip(rb.offsets, rb.in_idx.split(counts), rb.out_idx.split(counts)):
        if len(src):
            out.index_add_(0, dst, features.index_select(0, src) @ weight[k])
    return out


def submanifold_conv3d(x: SparseTensor, weight: Tensor, kernel: Triple, bias: Tensor | None = None) -> SparseTensor:
    """Submanifold conv of ``x`` with ``weight`` ``(K, C_in, C_out)`` (+ ``bias``): same sites."""
    rb = submanifold_rulebook(x, kernel)
    return x.replace_features(apply_rulebook(x.features, weight, rb, bias))


def sparse_conv3d(x: SparseTensor, weight: Tensor, kernel: Triple, stride: Triple, padding: Triple,
                  bias: Tensor | None = None) -> SparseTensor:
    """Regular sparse conv of ``x`` with ``weight`` ``(K, C_in, C_out)`` (+ ``bias``): new sites.

    With a bias the dense equivalent is non-zero everywhere; the sparse result holds it only at
    the reachable sites (as spconv).
    """
    rb, coords, shape = strided_rulebook(x, kernel, stride, padding)
    return SparseTensor(coords, apply_rulebook(x.features, weight, rb, bias), shape, x.batch_size)


def dense_weight(weight: Tensor, kernel: Triple) -> Tensor:
    """A ``(K, C_in, C_out)`` sparse-conv weight as the ``(C_out, C_in, Kz, Ky, Kx)`` of ``F.conv3d``."""
    k, c_in, c_out = weight.shape
    return weight.permute(2, 1, 0).reshape(c_out, c_in, *kernel)


class _SparseConvBase(nn.Module):
    """Weight ``(K, C_in, C_out)`` initialised as ``nn.Conv3d`` (Kaiming uniform, fan-in)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int]) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = _triple(kernel_size)
        k = math.prod(self.kernel_size)
        self.weight = nn.Parameter(torch.empty(k, in_channels, out_channels))
        bound = 1.0 / math.sqrt(in_channels * k)  # = kaiming_uniform_(a=sqrt(5)) of nn.Conv3d
        nn.init.uniform_(self.weight, -bound, bound)

    def _check(self, x: SparseTensor) -> None:
        """Fail early, with the layer's name, on a channel mismatch."""
        if x.num_channels != self.in_channels:
            raise ValueError(f"{type(self).__name__} expects {self.in_channels} channels; got {x.num_channels}")


class SubMConv3d(_SparseConvBase):
    """Submanifold 3D conv (odd kernel, 'same' padding, stride 1): output sites = input sites."""

    def forward(self, x: SparseTensor, weight: Tensor | None = None, bias: Tensor | None = None) -> SparseTensor:
        """Convolve ``x`` (with this layer's weight, or ``weight`` when given, e.g. BN-folded)."""
        self._check(x)
        return submanifold_conv3d(x, self.weight if weight is None else weight, self.kernel_size, bias)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}"


class SparseConv3d(_SparseConvBase):
    """Regular sparse 3D conv: ``F.conv3d(dense, w, stride, padding)`` at every site it can reach."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | Sequence[int],
                 stride: int | Sequence[int] = 1, padding: int | Sequence[int] = 0) -> None:
        super().__init__(in_channels, out_channels, kernel_size)
        self.stride = _triple(stride)
        self.padding = _triple(padding)

    def forward(self, x: SparseTensor, weight: Tensor | None = None, bias: Tensor | None = None) -> SparseTensor:
        """Convolve ``x`` (with this layer's weight, or ``weight`` when given, e.g. BN-folded)."""
        self._check(x)
        return sparse_conv3d(x, self.weight if weight is None else weight, self.kernel_size, self.stride,
                             self.padding, bias)

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}")


# ---------------------------------------------------------------------------------------------
# BatchNorm: batch statistics in training, folded into the preceding linear map in eval


def batch_norm_rows(bn: nn.BatchNorm1d, x: Tensor) -> Tensor:
    """``bn(x)`` on rows ``(N, C)``; with fewer than 2 rows in training it uses the running stats
    instead of batch stats (BatchNorm1d raises there; an empty or single-voxel scan must not crash)."""
    if bn.training and x.shape[0] < 2:
        return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
    return bn(x)


def bn_scale_shift(bn: nn.modules.batchnorm._BatchNorm) -> tuple[Tensor, Tensor]:
    """Eval-mode BN as ``x * scale + shift`` (per channel), to fold into the preceding conv/linear."""
    assert bn.running_var is not None and bn.running_mean is not None
    scale = torch.rsqrt(bn.running_var + bn.eps)
    if bn.weight is not None:
        scale = scale * bn.weight
    shift = -bn.running_mean * scale
    if bn.bias is not None:
        shift = shift + bn.bias
    return scale, shift


class SparseBatchNormReLU(nn.Module):
    """BatchNorm1d over the active sites' features, then ReLU (the sites' statistics, not the zeros')."""

    def __init__(self, channels: int, eps: float = 1e-3, momentum: float = 0.01) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Same sites, normalised + rectified features."""
        return x.replace_features(torch.relu(batch_norm_rows(self.bn, x.features)))


class SparseConvBNReLU(nn.Module):
    """Sparse conv (submanifold or regular) + BatchNorm1d + ReLU.

    Training: batch statistics over the active sites. Eval: BN folded into the conv (weight scaled
    per output channel, shift as bias), ReLU in place - one pass over the features instead of three.
    """

    def __init__(self, conv: SubMConv3d | SparseConv3d, eps: float = 1e-3, momentum: float = 0.01) -> None:
        super().__init__()
        self.conv = conv
        self.bn = nn.BatchNorm1d(conv.out_channels, eps=eps, momentum=momentum)

    def forward(self, x: SparseTensor) -> SparseTensor:
        """``relu(bn(conv(x)))`` on the conv's output sites."""
        if self.training:
            y = self.conv(x)
            return y.replace_features(torch.relu(batch_norm_rows(self.bn, y.features)))
        scale, shift = bn_scale_shift(self.bn)
        y = self.conv(x, self.conv.weight * scale, shift)
        return y.replace_features(y.features.relu_())


def block_conv_transpose2d(x: Tensor, weight: Tensor, bias: Tensor | None = None,
                           relu_out: Tensor | None = None) -> Tensor:
    """``F.conv_transpose2d(x, weight, bias, stride=k)`` for a ``k x k`` kernel (no overlap), as one matmul.

    Each input pixel writes its own ``k x k`` output block, so the op is ``(C_out k k, C_in) @ x``
    plus a pixel shuffle; on this CPU build that is ~4x faster than the library transposed conv.
    With ``relu_out`` (a ``(B, C_out, H k, W k)`` view, no autograd) the ReLU of the result is
    written there directly, the shuffle and the ReLU fused into one copy.
    """
    b, c_in, h, w = x.shape
    k = weight.shape[2]
    c_out = weight.shape[1]
    wm = weight.permute(1, 2, 3, 0).reshape(c_out * k * k, c_in)
    cols = x.reshape(b, c_in, h * w)
    if bias is None:
        y = torch.matmul(wm, cols)
    else:  # bias fused into the matmul (no extra pass over, or copy of, the big output)
        y = torch.baddbmm(bias.repeat_interleave(k * k)[None, :, None], wm.expand(b, -1, -1), cols)
    y = y.view(b, c_out, k, k, h, w).permute(0, 1, 4, 2, 5, 3)  # (b, c, h, ki, w, kj)
    if relu_out is not None:
        torch.clamp(y, min=0.0, out=relu_out.view(b, c_out, h, k, w, k))
        return relu_out
    return y.reshape(b, c_out, h * k, w * k)


class ConvBNReLU2d(nn.Module):
    """Dense 2D conv (or ``k x k`` stride-``k`` transposed conv) + BatchNorm2d + ReLU.

    In eval the BN is folded into the conv weight and bias (one pass less over the map).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1,
                 transposed: bool = False, eps: float = 1e-3, momentum: float = 0.01) -> None:
        super().__init__()
        self.transposed = transposed
        if transposed:
            if kernel_size != stride:
                raise ValueError("ConvBNReLU2d: transposed convs need kernel_size == stride (up-sampling blocks)")
            self.conv: nn.Conv2d | nn.ConvTranspose2d = nn.ConvTranspose2d(
                in_channels, out_channels, kernel_size, stride=stride, bias=False)
        else:
            self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride,
                                  padding=(kernel_size - 1) // 2, bias=False)
        self.bn = nn.BatchNorm2d(out_channels, eps=eps, momentum=momentum)

    def forward(self, x: Tensor, out: Tensor | None = None) -> Tensor:
        """``relu(bn(conv(x)))``; ``out`` (eval, no autograd, transposed only): write the result there."""
        if self.training:
            if out is not None:
                raise ValueError("ConvBNReLU2d: out= is an inference-only path")
            w = self.conv.weight
            y = block_conv_transpose2d(x, w) if self.transposed else self._conv2d(x, w, None)
            return torch.relu(self.bn(y))
        scale, shift = bn_scale_shift(self.bn)
        if self.transposed:
            y = block_conv_transpose2d(x, self.conv.weight * scale.view(1, -1, 1, 1), shift, relu_out=out)
            return y if out is not None else y.relu_()
        if out is not None:
            raise ValueError("ConvBNReLU2d: out= is only supported for the transposed (up-sampling) block")
        return self._conv2d(x, self.conv.weight * scale.view(-1, 1, 1, 1), shift).relu_()

    def _conv2d(self, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        c = self.conv
        return F.conv2d(x, weight, bias, c.stride, c.padding)


# ---------------------------------------------------------------------------------------------
# Voxelisation


@dataclass(frozen=True)
class Voxels:
    """A voxelised batch: cropped ``points`` ``(M, 4)`` of all clouds, ``point_voxel`` ``(M,)`` row of
    each point's voxel in ``coords`` ``(V, 4)`` (b, z, y, x; sorted, unique), and ``counts`` ``(V,)``."""

    points: Tensor
    point_voxel: Tensor
    coords: Tensor
    counts: Tensor
    spatial_shape: Triple
    batch_size: int

    def mean(self, values: Tensor) -> Tensor:
        """Per-voxel mean of per-point ``values`` ``(M, C)`` -> ``(V, C)``."""
        sums = values.new_zeros(len(self.coords), values.shape[1]).index_add_(0, self.point_voxel, values)
        return sums / self.counts.to(values.dtype)[:, None]

    def max(self, values: Tensor) -> Tensor:
        """Per-voxel max of per-point ``values`` ``(M, C)`` -> ``(V, C)`` (every voxel has a point)."""
        out = values.new_zeros(len(self.coords), values.shape[1])
        index = self.point_voxel[:, None].expand(-1, values.shape[1])
        return out.scatter_reduce(0, index, values, reduce="amax", include_self=False)

    def centres(self, grid: BEVGrid) -> Tensor:
        """``(V, 3)`` metric x, y, z of the voxel centres."""
        c = self.coords.to(torch.float32)
        return torch.stack([grid.x_min + (c[:, 3] + 0.5) * grid.cell, grid.y_min + (c[:, 2] + 0.5) * grid.cell,
                            grid.z_min + (c[:, 1] + 0.5) * grid.cell_z], dim=1)


def voxelize(points: Sequence[Tensor], grid: BEVGrid) -> Voxels:
    """Crop each ``(N_i, 4)`` cloud to ``grid``'s range and assign voxels ``(iz, iy, ix)`` of ``grid``.

    Indices follow :meth:`BEVGrid.voxel_coords` (floor, clamped to the grid).
    """
    kept, batch = [], []
    for b, p in enumerate(points):
        if p.ndim != 2 or p.shape[1] != 4:
            raise ValueError(f"point cloud {b} must have shape (N, 4); got {tuple(p.shape)}")
        p = p.to(torch.float32)
        p = crop_to_range(p, grid)
        kept.append(p)
        batch.append(torch.full((len(p),), b, dtype=torch.int64))
    if not kept:
        pts, bidx = torch.zeros(0, 4), torch.zeros(0, dtype=torch.int64)
    else:
        pts = torch.cat(kept) if len(kept) > 1 else kept[0]
        bidx = torch.cat(batch) if len(batch) > 1 else batch[0]
    shape = grid.shape
    iz = torch.floor((pts[:, 2] - grid.z_min) / grid.cell_z).long().clamp_(0, shape[0] - 1)
    iy = torch.floor((pts[:, 1] - grid.y_min) / grid.cell).long().clamp_(0, shape[1] - 1)
    ix = torch.floor((pts[:, 0] - grid.x_min) / grid.cell).long().clamp_(0, shape[2] - 1)
    keys = _linear_keys(bidx, iz, iy, ix, shape)
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    counts = torch.bincount(inverse, minlength=len(uniq))
    return Voxels(pts, inverse, _decode_keys(uniq, shape), counts, shape, len(points))
