"""A bounded LRU cache whose byte bound is the memory its values really hold.

:func:`_nbytes` counts every buffer under a value once and in full (a view pins its whole base),
and on insertion :func:`_owned` gives each array its own storage: arrays of ``offheap_min_bytes``
or more move to a memory map of their own (:func:`hydra_env.runtime.anonymous_buffer`), smaller
views of larger buffers are copied. Evicting a large value then returns its pages to the OS
instead of leaving a hole in the malloc heap (:mod:`hydra_env.env.messages` explains why the env
needs this; figures in docs/benchmarks.md).
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from hydra_env.runtime import anonymous_buffer

__all__ = ["CacheStats", "LRUCache"]

T = TypeVar("T")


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
    """Hits, misses and size of an :class:`LRUCache`."""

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
    temporaries have just been freed: :class:`~hydra_env.env.messages.MessageCache` trims the heap
    there).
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
        if self.max_entries > 0:
            value = self._store(key, value)
        self._missed()
        return value

    def _store(self, key: Hashable, value: T) -> T:
        """Insert a computed ``value`` (as :func:`_owned` makes it) and evict down to the bounds."""
        if self.offheap_min_bytes is not None:
            value = _owned(value, self.offheap_min_bytes)
        size = _nbytes(value)
        self._data[key] = (value, size)
        self.stats.nbytes += size
        kind = _kind(key)
        self.stats.by_kind[kind] = self.stats.by_kind.get(kind, 0) + 1
        while self._over_bounds():
            old_key, (_, old_size) = self._data.popitem(last=False)
            self.stats.nbytes -= old_size
            self.stats.by_kind[_kind(old_key)] -= 1
        self.stats.entries = len(self._data)
        return value

    def _over_bounds(self) -> bool:
        """Too many entries, or too many bytes while more than the newest entry is held."""
        too_many_bytes = self.max_bytes is not None and self.stats.nbytes > self.max_bytes and len(self._data) > 1
        return len(self._data) > self.max_entries or too_many_bytes

    def _missed(self) -> None:
        """Tell ``on_miss`` a miss has been handled."""
        if self.on_miss is not None:
            self.on_miss()

    def clear(self) -> None:
        """Drop every entry and reset the statistics."""
        self._data.clear()
        self.stats = CacheStats()

    def __len__(self) -> int:
        """Entries held."""
        return len(self._data)


def _kind(key: Hashable) -> str:
    """What ``stats.by_kind`` files an entry under: the first element of a tuple key, else ``"?"``."""
    return str(key[0]) if isinstance(key, tuple) and key else "?"
