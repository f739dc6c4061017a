"""Forward-mode derivatives through functions that contain ``jax.custom_vjp`` calls.

The filters' weighted sum is a ``jax.custom_vjp`` (a reverse pass that recomputes tap weights
instead of storing them), and JAX refuses forward mode through a custom VJP. Least-squares
solvers need the (m, n) Jacobian of the residuals for n of 3-4 global parameters, i.e. n JVPs.
Built instead by transposing the reverse pass (J v as the VJP of u -> J^T u, two reverse passes
per tangent), every Levenberg-Marquardt, Dogleg or Gauss-Newton step costs several times more
than by forward mode (``python -m studies.fitting --parts jacobian``,
studies/results/fitting_timing_fwd.md).

``without_custom_vjp(fn)`` is ``fn`` with every ``custom_vjp_call`` replaced by the primal
computation it wraps, so plain autodiff, forward mode included, applies to it. The primal is the
same code, so values and derivatives are the same (up to float rounding); only the memory-saving
reverse rule is gone, which forward mode does not use. ``fn`` is traced inside
``filters.core.xla_primal()``, so that the weighted sums' primal is the XLA code (outside it,
the primal of an undifferentiated call runs the CPU kernels, an FFI call with no derivative).
It re-traces ``fn`` to a jaxpr and evaluates it, inlining custom-derivative, jit and checkpoint
calls and rewriting the sub-jaxprs of the other higher-order primitives (scan, while, cond)
the same way.
"""

from __future__ import annotations

import jax
from jax.extend.core import ClosedJaxpr, Literal

from ..filters.core import xla_primal

# call-like primitives evaluated inline: name -> the param holding the called jaxpr. Custom JVP
# rules go too (their primitive cannot be re-bound from a jaxpr): their primal's own derivative
# is the same except where a rule guards a singularity (e.g. logaddexp at infinity).
_INLINED = {"custom_vjp_call": "call_jaxpr", "custom_jvp_call": "call_jaxpr", "jit": "jaxpr",
            "pjit": "jaxpr", "closed_call": "call_jaxpr", "checkpoint": "jaxpr", "remat": "jaxpr"}


def _eval(closed, *args):
    if not isinstance(closed, ClosedJaxpr):  # checkpoint holds an open jaxpr without consts
        closed = ClosedJaxpr(closed, ())
    env = dict(zip(closed.jaxpr.constvars, closed.consts))
    env.update(zip(closed.jaxpr.invars, args))
    read = lambda v: v.val if isinstance(v, Literal) else env[v]
    for eqn in closed.jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        inlined = _INLINED.get(eqn.primitive.name)
        if inlined:
            outs = _eval(eqn.params[inlined], *invals)
        else:
            params = {k: _rewrite(v) for k, v in eqn.params.items()}
            outs = eqn.primitive.bind(*invals, **params)
            outs = outs if eqn.primitive.multiple_results else [outs]
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in closed.jaxpr.outvars]


def _rewrite(param):
    """A sub-jaxpr (or tuple of them, cond's branches) without custom VJPs; other params as is."""
    if isinstance(param, ClosedJaxpr):
        avals = [jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in param.jaxpr.invars]
        return jax.make_jaxpr(lambda *a: _eval(param, *a))(*avals)
    if isinstance(param, tuple) and param and all(isinstance(p, ClosedJaxpr) for p in param):
        return tuple(_rewrite(p) for p in param)
    return param


def without_custom_vjp(fn):
    """``fn(*args)`` (arrays or pytrees of arrays) with its custom VJPs replaced by their primal
    computation, so ``jax.jvp`` / ``jax.jacfwd`` apply. Traced anew at each call: use it inside
    a jitted function."""
    def primal(*args):
        with xla_primal():
            closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        return jax.tree.unflatten(jax.tree.structure(shape), _eval(closed, *jax.tree.leaves(args)))

    return primal
