"""The one timer of the demo and the studies: compile time apart, then the median of steady calls.

``time_call(fn, *args)`` times a ``jax.jit``-ed function (or any callable returning arrays):
the compilation is timed on its own, then ``repeats`` calls after a warm-up, each waited for
(``jax.block_until_ready``). Wall-clock seconds of this machine: compare methods only within
one run.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

__all__ = ["time_call"]


def _block(x):
    import jax

    return jax.block_until_ready(x)


def time_call(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> dict:
    """Time ``fn(*args)``.

    A jitted ``fn`` is compiled ahead of time (``lower(...).compile()``), which is
    ``compile_s``, and the executable is timed. Any other callable: its first call stands for
    the compilation (tracing, XLA compilation, caches filled) and ``compile_s`` is that call's
    time minus the median of the steady calls. Then ``warmup`` untimed calls (the first one
    included) and ``repeats`` timed ones; ``warmup=0``, for a function already run, makes the
    first call one of the timed ones and ``compile_s`` 0.

    Returns {compile_s, median_s, min_s, runs, result, compiled}: ``compiled`` is the
    executable (or ``fn`` itself), to time again without recompiling.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    compile_s, first_s, call = 0.0, None, fn
    if hasattr(fn, "lower"):
        t = time.perf_counter()
        call = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t
    runs = []
    t = time.perf_counter()
    try:
        result = _block(call(*args))
    except TypeError:
        # An executable whose function closes over arrays (a network's weights) can refuse
        # its own arguments when called ahead-of-time; the jit wrapper then times the same
        # computation (compiled once more, untimed).
        call = fn
        result = _block(call(*args))
        t = None
    if t is not None:
        first_s = time.perf_counter() - t
    if warmup == 0 and first_s is not None:  # already warm: the first call counts
        runs.append(first_s)
    for _ in range(warmup - 1):
        result = _block(call(*args))
    for _ in range(repeats - len(runs)):
        t = time.perf_counter()
        result = _block(call(*args))
        runs.append(time.perf_counter() - t)
    median = float(np.median(runs))
    if call is fn and not hasattr(fn, "lower") and warmup > 0 and first_s is not None:
        compile_s = max(first_s - median, 0.0)
    return {"compile_s": compile_s, "median_s": median, "min_s": float(min(runs)),
            "runs": runs, "result": result, "compiled": call}
