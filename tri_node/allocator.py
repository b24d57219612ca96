"""Process-wide tuning of glibc's allocator for frame-after-frame work on large arrays.

By default glibc serves every allocation above its mmap threshold (128 KiB, raised on the fly
up to 32 MiB) with a fresh ``mmap`` and returns it to the kernel on ``free``, and trims the heap
when more than twice that is free at its top. A node that allocates the same few-MB arrays for
every frame (a 100,000-match frame needs ~20 MB of temporaries) then takes a page fault for
every 4 KiB page it touches, every frame: measured here, a third of the time of the core at
100,000 points and half of the relay baseline's conversion time.

:func:`keep_freed_memory` sets fixed thresholds so that freed blocks stay in the heap for the
next frame. The price is that up to ``limit_bytes`` of freed memory may stay resident. The
triangulation node, the benchmark's relay baseline and ``tri_node replay`` call it at start-up;
it does nothing (and returns False) where glibc's ``mallopt`` is not available.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

#: mallopt parameters (glibc malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

#: Default limit: allocations below it come from the heap, and this much may stay free there.
DEFAULT_LIMIT_BYTES = 256 * 1024 * 1024


def keep_freed_memory(limit_bytes: int = DEFAULT_LIMIT_BYTES) -> bool:
    """Keep freed blocks below ``limit_bytes`` in the heap instead of unmapping them.

    Parameters
    ----------
    limit_bytes : int
        Allocations smaller than this are served from the heap (glibc caps it at 32 MiB on
        64-bit systems; larger values are clipped), and the heap is trimmed only when more than
        this is free at its top.

    Returns
    -------
    bool
        True if both settings were applied (Linux with glibc).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    mmap_limit = min(int(limit_bytes), 32 * 1024 * 1024)  # glibc's HEAP_MAX for the threshold
    trim_limit = min(int(limit_bytes), 2**31 - 1)
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_limit)) and bool(
        mallopt(_M_TRIM_THRESHOLD, trim_limit)
    )
