"""Process-level allocator tuning: keep freed large buffers in the heap instead of unmapping them.

glibc serves allocations above its mmap threshold (128 kB at start, adapting up to 32 MB) with
fresh ``mmap`` pages and trims the heap top after large frees, so every feature map, pseudo-image
or convolution workspace of a forward pass (1-8 MB each) is page-faulted in again on the next
call. In this project's VMs a page fault is expensive: with the threshold pinned at 32 MB and
trimming at 512 MB the detectors' encode + decode runs 1.2-1.7x faster and individual layers up
to 10x (``benchmarks/bench_detectors.py``; see docs/benchmarks.md). The cost is a resident set
that stays at its peak. Set ``HYDRA_ENV_MALLOC_TUNING=0`` to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["tune_malloc", "malloc_tuned"]

_M_TRIM_THRESHOLD = -1  # glibc <malloc.h>
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 2**20  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
TRIM_THRESHOLD = 512 * 2**20

_tuned: bool | None = None


def tune_malloc(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Pin glibc's mmap and trim thresholds (once per process); True if the allocator was tuned.

    A no-op returning False off Linux/glibc, when ``HYDRA_ENV_MALLOC_TUNING=0``, or when glibc
    rejects a value.
    """
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    if os.environ.get("HYDRA_ENV_MALLOC_TUNING", "1").strip() in ("0", "false", "no", "off"):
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


def malloc_tuned() -> bool:
    """Whether :func:`tune_malloc` has tuned this process's allocator."""
    return bool(_tuned)
