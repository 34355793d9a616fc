"""The process's memory: glibc's heap retention and the resident set.

glibc's malloc serves a block above its mmap threshold (128 KiB at start) with its own ``mmap``,
given back to the OS when freed; but the first time such a block is freed it raises the threshold
to that block's size (up to 32 MiB), so the odometry's per-frame arrays of a few MiB (patch
tables, the 3D CAE's batch buffers, KD-trees) come from the heap from then on, and a freed heap
block stays resident until the top of the heap is free. Two front ends running at once thus keep
their peak's worth each. :func:`limit_heap_retention` fixes the thresholds (which also turns the
raising off): freed big blocks go back at once. The cost is a fresh mmap and page faults per big
block, measured in ``scripts/bench_memory.py`` with the RSS it saves (docs/results.md, Memory):
~100 MiB of a 40-frame run's peak for 40-50 % more wall time on 2 cores, so ``caelo-graph`` fixes
them only where asked (``CAELO_GRAPH_LOW_MEMORY=1``, :func:`limit_if_asked`).
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

M_TRIM_THRESHOLD = -1  # mallopt parameters, <malloc.h>
M_MMAP_THRESHOLD = -3
HEAP_THRESHOLD = 128 * 1024  # bytes: glibc's own starting mmap threshold
# Set by the user, these already choose glibc's thresholds, and we leave them as they are.
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES")

SWITCH = "CAELO_GRAPH_LOW_MEMORY"  # "1": the CLI fixes glibc's thresholds at start

_applied: bool | None = None


def limit_if_asked() -> bool:
    """:func:`limit_heap_retention` where ``$CAELO_GRAPH_LOW_MEMORY`` is ``1``; else nothing (False)."""
    return limit_heap_retention() if os.environ.get(SWITCH) == "1" else False


def limit_heap_retention(threshold: int = HEAP_THRESHOLD) -> bool:
    """Fix glibc's mmap and trim thresholds at ``threshold`` bytes, once per process; True where
    they are set (now or before). A no-op (False) off Linux, on another C library (musl, macOS'
    libSystem keep no such threshold) and where the user set glibc's malloc variables
    (``USER_SETTINGS``): theirs stand."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return False
    if any(name in os.environ for name in USER_SETTINGS):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _applied = bool(mallopt(M_MMAP_THRESHOLD, threshold)) and bool(mallopt(M_TRIM_THRESHOLD, threshold))
    return _applied


def rss_mib() -> float:
    """Resident set size of this process now (MiB); ``peak_rss_mib`` where /proc is missing."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return peak_rss_mib()
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far (MiB; ``ru_maxrss`` is KiB on Linux, bytes
    on macOS)."""
    import resource  # Unix only

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10
