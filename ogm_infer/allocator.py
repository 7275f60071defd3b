"""Keep freed memory in the process, so that a scan's temporaries do not page-fault every time.

Each scan allocates and frees the same large arrays (points, masks, grids, forecasts, a backend's
outputs). glibc's malloc serves blocks from a few hundred kB up with fresh ``mmap`` pages and
returns them on free, so every scan pays the page faults (and the kernel's zeroing) again; on the
development VM that is half of scan -> grid (``ogm-bench preprocess``). Raising the mmap
threshold and the trim threshold keeps those pages in the heap for the next scan, at the cost of
holding the process's peak heap.

This is process-wide, so the library never does it on its own: the runtime's entry points
(``ogm-predict``, ``ogm-serve``, the benchmarks) call :func:`keep_freed_memory`, and a planner
embedding the runtime decides for its own process (the call, or glibc's environment variables
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` set before it starts). The Docker
image runs ``ogm-serve``, which makes the call.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt() parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc refuses an mmap threshold above 32 MiB on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX).
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 512 * 1024 * 1024


def keep_freed_memory(mmap_threshold: int = MMAP_THRESHOLD,
                      trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Serve blocks below ``mmap_threshold`` bytes from the heap and keep up to
    ``trim_threshold`` bytes of freed heap. Returns whether glibc took both settings (False on
    another C library, where nothing changes)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and \
        bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
