"""Allocator settings for the long-running CLI process.

Why: the TSDF update works on ~1 MB numpy temporaries per keyframe. glibc serves blocks that
large with fresh mmap()s and trims freed heap eagerly, so every keyframe paid for its page faults:
`bench map` measured integrate at 9.4 ms median with the defaults and 5.4 ms with these settings
(7-Scenes dev, 256x192). The cost is that the process keeps its high-water mark of freed memory
(tens of MB), which suits a dedicated capture process.
"""
from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_THRESHOLD = -3


def tune_allocator() -> bool:
    """Raise glibc's mmap and trim thresholds; True when applied (False off glibc)."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    ok = mallopt(M_MMAP_THRESHOLD, 32 * 1024 * 1024)      # glibc's maximum on 64-bit
    ok &= mallopt(M_TRIM_THRESHOLD, 512 * 1024 * 1024)
    ok &= mallopt(M_TOP_PAD, 64 * 1024 * 1024)
    return bool(ok)


def release_memory() -> None:
    """Give freed heap memory back to the system (glibc `malloc_trim`) after a large job."""
    name = ctypes.util.find_library("c")
    try:
        ctypes.CDLL(name).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        pass
