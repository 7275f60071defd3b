"""Process-wide malloc settings: keep freed memory in the process, so that a scan's temporaries
do not page-fault every time, and cap the number of malloc arenas.

Each scan allocates and frees the same large arrays (points, masks, grids, forecasts, a backend's
outputs). glibc's malloc serves blocks from a few hundred kB up with fresh ``mmap`` pages and
returns them on free, so every scan pays the page faults (and the kernel's zeroing) again; on the
development VM that is half of scan -> grid (``ogm-bench preprocess``). Raising the mmap
threshold and the trim threshold keeps those pages in the heap for the next scan, at the cost of
holding the process's peak heap.

glibc also gives each thread that allocates an arena of its own (up to 8 per core), and memory
freed in one arena serves only that arena's later requests. A server whose threads (event loop,
codec pool, inference workers, the backend's) take turns at the same kinds of allocation then
can hold a working set in each arena: in a 30-minute soak of ``ogm-serve`` RSS kept rising with glibc's
default arenas and stayed flat with two (docs/SERVICE.md, "Soak and memory").
:func:`cap_malloc_arenas` sets that cap, as ``MALLOC_ARENA_MAX`` in the environment does; it acts
on arenas created after the call, so a process makes it before it starts its threads.

Both are process-wide, so the library never makes either call on its own: the runtime's entry points
(``ogm-predict``, ``ogm-serve``, the benchmarks) call :func:`keep_freed_memory`, ``ogm-serve``
also :func:`cap_malloc_arenas` (both per its settings), and a planner embedding the runtime
decides for its own process (the calls, or glibc's environment variables
``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_`` and ``MALLOC_ARENA_MAX`` set before it
starts).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from typing import Any

from .errors import ConfigError

# mallopt() parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_M_ARENA_MAX = -8
# glibc refuses an mmap threshold above 32 MiB on 64-bit systems (DEFAULT_MMAP_THRESHOLD_MAX).
MMAP_THRESHOLD = 32 * 1024 * 1024
TRIM_THRESHOLD = 512 * 1024 * 1024


def _mallopt() -> Any | None:
    """glibc's ``mallopt``, or None where the C library has none."""
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return None
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return mallopt


def keep_freed_memory(mmap_threshold: int = MMAP_THRESHOLD,
                      trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Serve blocks below ``mmap_threshold`` bytes from the heap and keep up to
    ``trim_threshold`` bytes of freed heap. Returns whether glibc took both settings (False on
    another C library, where nothing changes)."""
    mallopt = _mallopt()
    if mallopt is None:
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and \
        bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))


def cap_malloc_arenas(arenas: int) -> bool:
    """Let malloc create at most ``arenas`` arenas (>= 1) from now on. Returns whether glibc took
    the setting (False on another C library, where nothing changes)."""
    if int(arenas) < 1:
        raise ConfigError(f"malloc arenas must be at least 1, got {arenas}")
    mallopt = _mallopt()
    return mallopt is not None and bool(mallopt(_M_ARENA_MAX, int(arenas)))
