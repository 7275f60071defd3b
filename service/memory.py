"""Giving freed heap back to the system (glibc ``malloc_trim``).

What the issue-12 soaks found (README, "Memory"): the runtime does not leak (tracemalloc's
Python-side total stays flat; RSS of an in-process stream is flat after warm-up), but glibc keeps
memory that onnxruntime and the request bodies freed inside its heaps, one heap per thread that
ever allocated. ``malloc_trim(0)`` returns those free pages; run every few seconds off the event
loop it costs milliseconds. On other C libraries there is nothing to call and this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import time
from typing import Callable

log = logging.getLogger("ogm_service")


def _load_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        fn = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


_TRIM = _load_trim()


def available() -> bool:
    return _TRIM is not None


def trim() -> float:
    """Return free heap pages to the system; the seconds it took (0 where not available)."""
    if _TRIM is None:
        return 0.0
    start = time.perf_counter()
    _TRIM(0)
    return time.perf_counter() - start
