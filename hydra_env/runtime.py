"""Process-level allocator tuning: keep freed large buffers in the heap instead of unmapping them.

glibc serves allocations above its mmap threshold (128 kB at start, adapting up to 32 MB) with
fresh ``mmap`` pages and trims the heap top after large frees, so every feature map, pseudo-image
or convolution workspace of a forward pass (1-8 MB each) is page-faulted in again on the next
call. In this project's VMs a page fault is expensive: with the threshold pinned at 32 MB and
trimming at 512 MB the detectors' encode + decode runs 1.2-1.7x faster and individual layers up
to 10x (``benchmarks/bench_detectors.py``; see docs/benchmarks.md). The cost is a resident set
that stays at its peak. Set ``HYDRA_ENV_MALLOC_TUNING=0`` to leave the allocator alone.

The tuning changes the whole host process, so no import does it: :func:`tune_allocator` is an
explicit call, made by ``HydraParallelEnv.__init__``, the ``hydra-env`` CLI and the bench runner's
workers for themselves (a script that runs detectors without an env calls it first).

Long-lived large buffers must not live in that heap: the message cache's feature maps and point
clouds (0.3-8 MB each, evicted in LRU order) were carved out of it between transient buffers, and
every eviction left a hole the heap could neither reuse whole nor return. A churn soak's heap grew
to 1.77 GB for 1.17 GB in use (RSS 2.0 GB at step 600 with ``cache_mb=1024``, growing; the same with
glibc's defaults, whose dynamic mmap threshold climbs to 32 MB as well). :func:`anonymous_buffer`
gives such values their own memory map, unmapped when the last reference goes, so the heap only
holds the per-step working set (``hydra_env.env.messages``; figures in docs/benchmarks.md).

That working set still fragments: torch allocates with ``posix_memalign(64)``, for which glibc
2.36 asks ``size + 64 + 32`` bytes, so the hole a freed buffer leaves does not fit the next buffer
of the same size unless it merges with a free neighbour, and the heap creeps up by 100-250 MB of
free but resident pages. A :class:`HeapTrimmer` returns them (``malloc_trim(0)``, ~12 ms;
re-faulting 64 MB costs ~16 ms) when the process's RSS beyond what the caches account for has
grown by ``slack`` since the last trim, at most every few seconds, which keeps the rest of the
tuning's gain. ``HYDRA_ENV_HEAP_TRIM=0`` switches it off.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import math
import mmap
import os
import sys
import time

__all__ = ["HEAP_SLACK", "HEAP_TRIM_INTERVAL_S", "HeapTrimmer", "allocator_tuned", "anonymous_buffer", "heap_stats",
           "rss_bytes", "trim_heap", "tune_allocator"]

_M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
TRIM_THRESHOLD = 512 * 2**20

HEAP_SLACK = 128 * 2**20
"""Growth of the RSS beyond the caches' accounted bytes (since the last trim) that triggers a trim."""
HEAP_TRIM_INTERVAL_S = 5.0
"""Least time between two trims: each one makes the next steps fault their working set in again
(a churn soak trimmed every 3 steps with 96 MB and no interval, every 17 with these values)."""

_tuned: bool | None = None


def tune_allocator(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Pin glibc's mmap and trim thresholds for this process (module docstring); True if tuned.

    Idempotent: only the first call acts, later calls return its result. A no-op returning False
    off Linux/glibc, when ``HYDRA_ENV_MALLOC_TUNING=0``, or when glibc rejects a value.
    """
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if _off("HYDRA_ENV_MALLOC_TUNING"):
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok_mmap = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)))
    _tuned = ok_mmap and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    return _tuned


def allocator_tuned() -> bool:
    """Whether :func:`tune_allocator` has tuned this process's allocator."""
    return bool(_tuned)


def _off(name: str) -> bool:
    """Whether environment variable ``name`` switches something off."""
    return os.environ.get(name, "1").strip().lower() in ("0", "false", "no", "off")


@functools.lru_cache(maxsize=1)
def _libc() -> ctypes.CDLL | None:
    """This process's C library (None off Linux or where it cannot be loaded)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def rss_bytes() -> int | None:
    """Resident set size of this process in bytes (``/proc/self/statm``; None where there is none)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * mmap.PAGESIZE
    except (OSError, ValueError, IndexError):
        return None


def trim_heap() -> bool:
    """Return the malloc heap's free pages to the OS (glibc ``malloc_trim(0)``); True if it did."""
    libc = _libc()
    trim = getattr(libc, "malloc_trim", None) if libc is not None else None
    if trim is None:
        return False
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    trim(0)
    return True


class HeapTrimmer:
    """Trims the malloc heap when the RSS not accounted for by caches has grown by ``slack`` bytes.

    Call :meth:`check` with the bytes the caller's caches hold (those live in their own memory
    maps, see :func:`anonymous_buffer`) after work that allocated and freed large temporaries.
    The first call records the unaccounted RSS as the floor; a call that finds it above floor +
    ``slack`` trims (at most once per ``min_interval_s``), and the RSS just after becomes the new
    floor (so growth that is really in use costs one trim, not one per call). Why: the heap's free
    pages (module docstring) are the part of the RSS that nothing bounds. ``slack=None``,
    ``HYDRA_ENV_HEAP_TRIM=0`` or a platform without ``/proc`` / ``malloc_trim`` make it a no-op.
    """

    def __init__(self, slack: int | None = HEAP_SLACK, min_interval_s: float = HEAP_TRIM_INTERVAL_S) -> None:
        if slack is not None and slack < 0:
            raise ValueError(f"HeapTrimmer: slack must be >= 0 or None; got {slack}")
        if not min_interval_s >= 0:
            raise ValueError(f"HeapTrimmer: min_interval_s must be >= 0; got {min_interval_s}")
        enabled = slack is not None and not _off("HYDRA_ENV_HEAP_TRIM") and rss_bytes() is not None
        self.slack = slack if enabled else None
        self.min_interval_s = float(min_interval_s)
        self.floor: int | None = None
        self.trims = 0
        self._last = -math.inf

    def check(self, accounted: int = 0) -> bool:
        """Trim if the RSS beyond ``accounted`` bytes exceeds the floor by more than ``slack``; True if trimmed."""
        if self.slack is None:
            return False
        rss = rss_bytes()
        if rss is None:
            return False
        other = rss - accounted
        if self.floor is None:
            self.floor = other
        if other <= self.floor + self.slack or time.monotonic() - self._last < self.min_interval_s:
            return False
        if not trim_heap():
            return False
        self._last = time.monotonic()
        self.trims += 1
        after = rss_bytes()
        self.floor = (after if after is not None else rss) - accounted
        return True


def anonymous_buffer(nbytes: int) -> mmap.mmap | bytearray:
    """A zero-filled writable buffer of ``nbytes`` outside the malloc heap (a private anonymous
    memory map), returned to the OS as soon as nothing references it.

    Why: a long-lived buffer inside the heap pins the pages around it after it is freed (see the
    module docstring); a mapping of its own is unmapped whole. Off POSIX, or for 0 bytes, a plain
    ``bytearray`` (no such guarantee).
    """
    if nbytes < 0:
        raise ValueError(f"anonymous_buffer: nbytes must be >= 0; got {nbytes}")
    flags = getattr(mmap, "MAP_PRIVATE", None)
    if nbytes == 0 or flags is None:
        return bytearray(nbytes)
    return mmap.mmap(-1, nbytes, flags=flags, prot=mmap.PROT_READ | mmap.PROT_WRITE)


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def heap_stats() -> dict[str, int] | None:
    """glibc's heap figures in bytes (``mallinfo2``): ``heap`` (obtained from the OS by brk/arenas),
    ``in_use``, ``free`` (held by the heap, not returned), ``top`` (the part of ``free`` at the top
    of the main heap, which trimming can return) and ``mmapped`` (large blocks mapped by malloc).
    None where ``mallinfo2`` is missing (not glibc, or glibc < 2.33).

    Why: RSS minus what the caches account for is either in use (a leak) or free in the heap
    (fragmentation); these two figures tell which.
    """
    libc = _libc()
    fn = getattr(libc, "mallinfo2", None) if libc is not None else None
    if fn is None:
        return None
    fn.argtypes = []
    fn.restype = _MallInfo2
    info = fn()
    return {"heap": int(info.arena), "in_use": int(info.uordblks), "free": int(info.fordblks),
            "top": int(info.keepcost), "mmapped": int(info.hblkhd)}
