"""``jit`` with the XLA options under which the filters run fast on CPU.

jaxdenoise's filters are long chains of elementwise work over shifted image planes, and loops
over taps (``lax.scan``). On jax 0.10's XLA:CPU, the default fusion emitters compile loop bodies
with dynamic slices into code several times slower than the older loop emitters, which also
compile faster (``python -m studies.bench_filters`` measures both). The option is a per-compilation
``compiler_options`` entry, so nothing global is changed: this ``jit`` is ``jax.jit`` with it, and
on other backends the option is ignored.

    from jaxdenoise.xla import jit
    fast = jit(lambda img, g, p: joint_bilateral(img, g, p))

Users who call ``jax.jit`` themselves can pass ``compiler_options=COMPILER_OPTIONS``.
"""

from __future__ import annotations

import functools

import jax
from jax import lax

__all__ = ["COMPILER_OPTIONS", "jit", "sum_slices"]

COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def jit(fun=None, /, **kwargs):
    """``jax.jit(fun, **kwargs)`` with ``COMPILER_OPTIONS`` merged under the caller's own
    ``compiler_options``. Usable as ``jit(f)``, ``@jit`` and ``functools.partial(jit, ...)``.

    JAX accepts ``compiler_options`` only on a top-level jit: called with traced arguments
    (inside another ``jit``, ``grad`` or ``vmap``) the function runs as a plain ``jax.jit``, and
    the enclosing computation's options decide."""
    if fun is None:
        return functools.partial(jit, **kwargs)
    options = {**COMPILER_OPTIONS, **(kwargs.pop("compiler_options", None) or {})}
    fast = jax.jit(fun, compiler_options=options, **kwargs)
    plain = jax.jit(fun, **kwargs)

    @functools.wraps(fun)
    def call(*args, **kw):
        traced = any(isinstance(a, jax.core.Tracer) for a in jax.tree.leaves((args, kw)))
        return (plain if traced else fast)(*args, **kw)

    call.lower = fast.lower
    call.trace = fast.trace
    call.eval_shape = fast.eval_shape
    return call


def sum_slices(x, axis: int, keepdims: bool = False):
    """Sum over a short axis (image parts, colour channels) as slice additions, which XLA
    fuses into the elementwise loops around them: as a reduce on XLA:CPU the same sum took
    10-20x as long (51 ms against 3.4 ms over the two parts of a 512x512 frame)."""
    out = lax.index_in_dim(x, 0, axis, keepdims=keepdims)
    for i in range(1, x.shape[axis]):
        out = out + lax.index_in_dim(x, i, axis, keepdims=keepdims)
    return out

