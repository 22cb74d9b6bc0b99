"""Action-independent perception of the environment, computed once and cached.

For every (frame, entity, model, domain) the env needs the entity's scan, its detector's message
(feature map + boxes), the ego's local decoding of that map (B_pred) and which objects the scan
hits. None of it depends on actions, so :class:`Perception` computes each on first use and keeps
it in a bounded LRU (:class:`LRUCache`), whose size and memory are reported in ``stats``.

The cache's byte bound is the memory its values really hold: ``_nbytes`` counts every buffer under
a value once and in full (a view pins its whole base), and on insertion :func:`_owned` gives each
array its own storage: arrays of ``OFFHEAP_MIN_BYTES`` or more move to a memory map of their own
(:func:`hydra_env.runtime.anonymous_buffer`), smaller views of larger buffers are copied. Evicting
a feature map then returns its pages to the OS instead of leaving a hole in the malloc heap, which
made a churn soak's RSS 2.0 GB and growing for ``cache_mb=1024`` (see docs/benchmarks.md).
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from hydra_env.data.frame import Frame, FrameSource, count_hits
from hydra_env.env.types import Message
from hydra_env.perception import zoo
from hydra_env.perception.adapt import adapt_to
from hydra_env.perception.detector import Detector
from hydra_env.perception.grid import base_frame_points, crop_to_range
from hydra_env.perception.types import Detections, ModelInfo
from hydra_env.runtime import HEAP_SLACK, HeapTrimmer, anonymous_buffer

__all__ = ["OFFHEAP_MIN_BYTES", "CacheStats", "LRUCache", "Perception"]

T = TypeVar("T")

STAGE1_ENTRIES = 1024
"""Stage-1 results kept (a few kB each, in their own LRU: noisy poses miss, and their entries must
not evict the feature maps)."""

OFFHEAP_MIN_BYTES = 256 * 2**10
"""Cached arrays at least this large get a memory map of their own (feature maps, point clouds,
adapted maps: 0.3-8 MB); smaller ones (boxes, hit counts, truth) stay in the heap, where they are
too small to fragment it."""


def _root(array: np.ndarray) -> np.ndarray:
    """The outermost ndarray ``array`` is a view of (itself if it owns its data)."""
    while isinstance(array.base, np.ndarray):
        array = array.base
    return array


def _buffers(value: Any, out: dict[int, int]) -> None:
    """Add to ``out`` (address -> bytes) every buffer the arrays and tensors under ``value`` keep alive."""
    if isinstance(value, torch.Tensor):
        if value.layout == torch.strided and not value.is_quantized:
            storage = value.untyped_storage()
            out[storage.data_ptr()] = max(out.get(storage.data_ptr(), 0), storage.nbytes())
        else:  # sparse / quantized: no single storage to point at
            out[id(value)] = value.element_size() * value.nelement()
    elif isinstance(value, np.ndarray):
        root = _root(value)
        address = root.__array_interface__["data"][0]
        out[address] = max(out.get(address, 0), int(root.nbytes))
    elif isinstance(value, (tuple, list)):
        for v in value:
            _buffers(v, out)
    elif isinstance(value, dict):
        for v in value.values():
            _buffers(v, out)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            _buffers(getattr(value, f.name), out)


def _nbytes(value: Any) -> int:
    """Memory held by a cached value (arrays, tensors, containers and dataclasses of them).

    Each underlying buffer counts once and whole: a view pins its entire base (a channel slice of
    a feature map keeps the full map alive), and two views of one buffer are one buffer.
    """
    out: dict[int, int] = {}
    _buffers(value, out)
    return sum(out.values())


def _offheap_tensor(t: torch.Tensor) -> torch.Tensor:
    """A contiguous copy of CPU tensor ``t`` in a memory map of its own."""
    buf = anonymous_buffer(t.nbytes)
    out = torch.frombuffer(buf, dtype=t.dtype, count=t.nelement()).view(t.shape)
    with torch.no_grad():
        out.copy_(t)
    return out


def _offheap_array(a: np.ndarray) -> np.ndarray:
    """A C-contiguous copy of ``a`` in a memory map of its own."""
    buf = anonymous_buffer(a.nbytes)
    out = np.frombuffer(buf, dtype=a.dtype, count=a.size).reshape(a.shape)
    out[...] = a
    return out


def _owned_tensor(t: torch.Tensor, offheap_min: int) -> torch.Tensor:
    """``t``, moved off the heap if large, copied if it is a view of a larger storage."""
    if t.device.type != "cpu" or t.layout != torch.strided or t.is_quantized or t.requires_grad:
        return t
    if t.nbytes >= offheap_min:
        return _offheap_tensor(t)
    if t.untyped_storage().nbytes() > t.nbytes:
        return t.clone(memory_format=torch.contiguous_format)
    return t


def _owned_array(a: np.ndarray, offheap_min: int) -> np.ndarray:
    """``a``, moved off the heap if large, copied if it is a view of a larger buffer."""
    if a.dtype.hasobject:
        return a
    if a.nbytes >= offheap_min and a.nbytes > 0:
        return _offheap_array(a)
    if _root(a).nbytes > a.nbytes:
        return a.copy()
    return a


def _owned(value: Any, offheap_min: int) -> Any:
    """``value`` with every array and tensor owning exactly its own memory, the large ones off-heap.

    Why: what the cache keeps must be what it counts (no hidden bases), and long-lived large
    buffers must not fragment the malloc heap (module docstring). Containers and dataclasses are
    rebuilt only where a member changed; anything else is returned as is.
    """
    if isinstance(value, torch.Tensor):
        return _owned_tensor(value, offheap_min)
    if isinstance(value, np.ndarray):
        return _owned_array(value, offheap_min)
    if type(value) in (tuple, list):
        items = [_owned(v, offheap_min) for v in value]
        return value if all(a is b for a, b in zip(items, value)) else type(value)(items)
    if type(value) is dict:
        items = {k: _owned(v, offheap_min) for k, v in value.items()}
        return value if all(items[k] is value[k] for k in value) else items
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = [f.name for f in dataclasses.fields(value) if f.init]
        changed = {n: new for n in fields if (new := _owned(getattr(value, n), offheap_min)) is not getattr(value, n)}
        return dataclasses.replace(value, **changed) if changed else value
    return value


@dataclass
class CacheStats:
    """Hits, misses and size of the perception cache."""

    hits: int = 0
    misses: int = 0
    entries: int = 0
    nbytes: int = 0
    compute_s: float = 0.0  # time spent computing misses
    by_kind: dict[str, int] = field(default_factory=dict)


class LRUCache:
    """A least-recently-used map from keys to computed values, bounded in entries and in bytes.

    With ``offheap_min_bytes`` set, a computed value is stored (and returned) as :func:`_owned`
    makes it: its arrays own exactly their memory, those of that many bytes or more in memory maps
    of their own, so that the byte bound is what the cache holds and evictions free it for real.
    ``on_miss`` is called after every miss has been computed and stored (the moment its
    temporaries have just been freed: :class:`Perception` trims the heap there).
    """

    def __init__(self, max_entries: int, max_bytes: int | None = None, offheap_min_bytes: int | None = None,
                 on_miss: Callable[[], object] | None = None) -> None:
        if max_entries < 0:
            raise ValueError(f"LRUCache: max_entries must be >= 0; got {max_entries}")
        if max_bytes is not None and max_bytes < 0:
            raise ValueError(f"LRUCache: max_bytes must be >= 0 or None; got {max_bytes}")
        if offheap_min_bytes is not None and offheap_min_bytes < 1:
            raise ValueError(f"LRUCache: offheap_min_bytes must be >= 1 or None; got {offheap_min_bytes}")
        self.max_entries = max_entries
        self.max_bytes = max_bytes
        self.offheap_min_bytes = offheap_min_bytes
        self.on_miss = on_miss
        self._data: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self.stats = CacheStats()

    def get(self, key: Hashable, compute: Callable[[], T]) -> T:
        """The value of ``key``, computed with ``compute()`` on a miss."""
        if key in self._data:
            self._data.move_to_end(key)
            self.stats.hits += 1
            return self._data[key][0]
        self.stats.misses += 1
        t0 = time.perf_counter()
        value = compute()
        self.stats.compute_s += time.perf_counter() - t0
        if self.max_entries == 0:
            self._missed()
            return value
        if self.offheap_min_bytes is not None:
            value = _owned(value, self.offheap_min_bytes)
        size = _nbytes(value)
        self._data[key] = (value, size)
        self.stats.nbytes += size
        kind = str(key[0]) if isinstance(key, tuple) and key else "?"
        self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + 1
        while len(self._data) > self.max_entries or (
                self.max_bytes is not None and self.stats.nbytes > self.max_bytes and len(self._data) > 1):
            old_key, (_, old_size) = self._data.popitem(last=False)
            self.stats.nbytes -= old_size
            old_kind = str(old_key[0]) if isinstance(old_key, tuple) and old_key else "?"
            self.stats.by_kind[old_kind] -= 1
        self.stats.entries = len(self._data)
        self._missed()
        return value

    def _missed(self) -> None:
        """Tell ``on_miss`` a miss has been handled."""
        if self.on_miss is not None:
            self.on_miss()

    def clear(self) -> None:
        self._data.clear()
        self.stats = CacheStats()

    def __len__(self) -> int:
        return len(self._data)


class Perception:
    """Scans, messages, local decodings and hit counts of a frame source, cached.

    ``ego_model`` names the zoo model whose collaborative path (fusion net + fused head) the ego
    runs; other models load from the zoo on first use. All models run in eval mode, no autograd.
    After each miss of either cache, ``heap_trimmer`` returns the malloc heap's free pages when
    the RSS beyond the caches' bytes has grown by ``heap_slack`` since its last trim (None: never;
    see :mod:`hydra_env.runtime`).
    """

    def __init__(self, source: FrameSource, ego_model: str = "pp-d0-s0", cache_entries: int = 4096,
                 zoo_dir: str | None = None, score_threshold: float = 0.1, cache_mb: float | None = 1024.0,
                 heap_slack: int | None = HEAP_SLACK) -> None:
        self.source = source
        self.zoo_dir = zoo_dir
        self.score_threshold = score_threshold
        self.collaborative = zoo.load_collaborative(ego_model, zoo_dir)
        self.ego_info: ModelInfo = self.collaborative.info
        self._models: dict[str, Detector] = {ego_model: self.collaborative.detector}
        self.heap_trimmer = HeapTrimmer(heap_slack)
        self.cache = LRUCache(cache_entries, None if cache_mb is None else int(cache_mb * 2**20),
                              offheap_min_bytes=OFFHEAP_MIN_BYTES, on_miss=self._after_miss)
        self.stage1_cache = LRUCache(min(cache_entries, STAGE1_ENTRIES), offheap_min_bytes=OFFHEAP_MIN_BYTES,
                                     on_miss=self._after_miss)

    def _after_miss(self) -> None:
        """Trim the heap if the memory outside both caches has crept up (see ``heap_trimmer``)."""
        self.heap_trimmer.check(self.cache.stats.nbytes + self.stage1_cache.stats.nbytes)

    # -- models -----------------------------------------------------------------------------
    def model(self, name: str) -> Detector:
        """The zoo detector ``name`` (loaded once)."""
        if name not in self._models:
            self._models[name] = zoo.load(name, self.zoo_dir)
        return self._models[name]

    def model_info(self, name: str) -> ModelInfo:
        if name in self._models:
            return self._models[name].info
        return zoo.card(name, self.zoo_dir).info

    # -- per frame --------------------------------------------------------------------------
    def truth(self, sequence: int, index: int) -> Frame:
        """Objects, agents and true poses of a frame (no scans)."""
        return self.cache.get(("truth", sequence, index), lambda: self.source.truth(sequence, index))

    def points(self, sequence: int, index: int, entity: int, domain: str) -> np.ndarray:
        """Base-frame points of entity index ``entity`` (cropped to the shared detection range)."""
        def compute() -> np.ndarray:
            scan = self.source.scan(sequence, index, entity, domain)
            height = self.truth(sequence, index).agent_sensor_heights[entity]
            return crop_to_range(base_frame_points(scan.points, height), self.ego_info.feature_grid)

        return self.cache.get(("points", sequence, index, entity, domain), compute)

    def hit_counts(self, sequence: int, index: int, entity: int, domain: str) -> np.ndarray:
        """``(N,)`` points of the scan on each object of the frame (object order of the frame)."""
        def compute() -> np.ndarray:
            scan = self.source.scan(sequence, index, entity, domain)
            return count_hits(self.truth(sequence, index).object_ids, scan.hit_ids)

        return self.cache.get(("hits", sequence, index, entity, domain), compute)

    @torch.no_grad()
    def message(self, sequence: int, index: int, entity: int, model: str, domain: str) -> Message:
        """The message of entity index ``entity`` running ``model`` on its ``domain`` scan."""
        def compute() -> Message:
            det = self.model(model)
            features = det.encode(self.points(sequence, index, entity, domain))
            return Message(features, det.decode(features, self.score_threshold), det.info)

        return self.cache.get(("message", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def local_decoding(self, sequence: int, index: int, entity: int, model: str, domain: str) -> Detections:
        """B_pred: the ego's collaborative path on that message's map alone (through ``adapt``)."""
        def compute() -> Detections:
            msg = self.message(sequence, index, entity, model, domain)
            return self.collaborative.local_decode(msg.features, msg.info, self.score_threshold)

        return self.cache.get(("local", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def adapted(self, sequence: int, index: int, entity: int, model: str, domain: str) -> torch.Tensor:
        """The message's map resampled to the ego's grid and channels (what a naive ego fuses)."""
        msg = self.message(sequence, index, entity, model, domain)
        if msg.info.feature_channels == self.ego_info.feature_channels and msg.info.feature_grid == self.ego_info.feature_grid:
            return msg.features  # same shape: adapt is the identity, nothing to cache twice

        def compute() -> torch.Tensor:
            msg = self.message(sequence, index, entity, model, domain)
            return adapt_to(msg.features, msg.info, self.ego_info)

        return self.cache.get(("adapted", sequence, index, entity, model, domain), compute)

    @torch.no_grad()
    def stage1(self, sequence: int, index: int, domain: str, members: Sequence[tuple[int, str, str]],
               poses: np.ndarray) -> Detections:
        """Intermediate fusion of the ego's map with ``members`` ``(entity, model, domain)`` placed at
        ``poses`` ``(M, 3)`` (ego frame). Cached on the exact pose values: a frame replayed with the
        same routes and poses (clean or fixed-bias noise, as when training a router) is fused once."""
        poses = np.ascontiguousarray(poses, dtype=np.float64)
        key = ("stage1", sequence, index, domain, tuple(members), poses.tobytes())
        return self.stage1_cache.get(key, lambda: self._fuse(sequence, index, domain, members, poses))

    @torch.no_grad()
    def ego_alone(self, sequence: int, index: int, domain: str) -> Detections:
        """Stage 1 with no intermediate collaborator: the ego's own detector (its message's boxes).

        Nothing is fused, so the ego decodes its map with the head its detector was trained with,
        as the paper's no-fusion and late-fusion baselines do; the fused path alone measured 0.03-0.05
        AP@0.5 below it (``docs/benchmarks.md``), and routing the ego alone through it made LATE and
        no fusion look worse than they are."""
        return self.message(sequence, index, 0, self.ego_info.name, domain).detections

    def _fuse(self, sequence: int, index: int, domain: str, members: Sequence[tuple[int, str, str]],
              poses: np.ndarray) -> Detections:
        """The ego's collaborative path over its own map and ``members``' adapted maps at ``poses``."""
        ego_f = self.message(sequence, index, 0, self.ego_info.name, domain).features
        maps = [self.adapted(sequence, index, e, m, d) for e, m, d in members]
        return self.collaborative.fuse(ego_f, maps, poses, self.score_threshold)
