"""Keeping freed memory in the process for reuse (glibc's malloc), for numpy's temporaries.

A batch of 32K paths makes hundreds of temporary arrays of 0.1 to 2 MB per bounce. glibc maps
large blocks fresh from the kernel and returns freed memory at the top of the heap, so these
arrays come back as new pages, each a page fault on first touch, a large share of the
integrator's CPU time on a virtual machine, where a fault is expensive
(``studies.bench_tracer.cpu_per_path`` measures it with and without these settings).
With blocks up to 32 MiB taken from the heap and up to 128 MiB of free heap kept, the pages are
reused. It is a setting of the whole process (the tracer's pipelines set it where they run);
it changes no result, only how much memory the process keeps from the OS (up to 128 MiB).
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's malloc.h
_MMAP_BYTES = 32 << 20
_TRIM_BYTES = 128 << 20
_state = None  # None until the first call, then whether the thresholds are set


def keep_freed_memory() -> bool:
    """Set the thresholds (once per process); False where the C library is not glibc."""
    global _state
    if _state is None:
        try:
            mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
        except (OSError, AttributeError):
            _state = False
            return _state
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
        _state = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_BYTES)) and bool(
            mallopt(_M_TRIM_THRESHOLD, _TRIM_BYTES))
    return _state
