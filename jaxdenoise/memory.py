"""Keep the memory XLA frees, for its next call (glibc's allocator, Linux).

XLA:CPU allocates every call's buffers afresh and frees them at the end. glibc serves blocks
above its mmap threshold (32 MB at most, and 64 MB in the arenas of other threads) with fresh
mappings and unmaps them when freed, so every page of such a buffer is faulted in again at
every call. A learned denoiser at 512x512 has buffers of over 100 MB (KPCN's 170 logit
planes alone), and the faults cost it a large share of its time
(``studies/results/memory.md``). ``retain_freed_memory`` sets glibc to one arena, no mappings
for large blocks and no trimming, so that freed memory stays in the process and is reused.

It is process-wide and must run before JAX starts its threads (the first computation): the
command line calls it; a script of a user's own may call it first, or set the equivalent
environment variables ``MALLOC_ARENA_MAX=1 MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=2147483647``
before Python starts. The price: memory freed is not given back to the system until the
process ends, so the process keeps the size of its largest call.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

__all__ = ["retain_freed_memory"]

# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8
SETTINGS = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, 2**31 - 1))


def retain_freed_memory() -> bool:
    """Set glibc's allocator to keep and reuse freed memory (module note); returns whether it
    took effect (False where the C library is not glibc or the platform is not Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return all(mallopt(param, value) == 1 for param, value in SETTINGS)
