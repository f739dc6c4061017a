"""Unconstrained parameterisations of positive filter parameters, for fitting.

Fitting works on an unconstrained vector u and the filter sees a positive parameter:
``log``: p = exp(u) (scale-free steps, the natural choice for sigmas spanning decades);
``softplus``: p = log(1 + e^u) (linear for large u, gentler growth). Both are pytree maps over a
flat dict name -> array and are exactly inverted by ``to_unconstrained``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

KINDS = ("log", "softplus")


def _check(kind):
    if kind not in KINDS:
        raise ValueError(f"unknown parameterisation {kind!r}; known: {KINDS}")


def softplus(u):
    """log(1 + e^u), stable for large |u|."""
    return jnp.logaddexp(u, 0.0)


def softplus_inverse(p):
    """The inverse of softplus for p > 0: p + log(-expm1(-p)), stable for small and large p."""
    return p + jnp.log(-jnp.expm1(-p))


def to_positive(u, kind: str = "log"):
    """Unconstrained pytree -> positive pytree."""
    _check(kind)
    f = jnp.exp if kind == "log" else softplus
    return jax.tree.map(f, u)


def to_unconstrained(p, kind: str = "log"):
    """Positive pytree -> unconstrained pytree; raises ValueError on a non-positive concrete
    value (naming the parameter) instead of returning NaN."""
    _check(kind)
    if isinstance(p, dict):
        for k, v in p.items():
            if not isinstance(v, jax.core.Tracer) and bool(jnp.any(jnp.asarray(v) <= 0)):
                raise ValueError(f"parameter {k!r} must be positive to be parameterised")
    f = jnp.log if kind == "log" else softplus_inverse
    return jax.tree.map(lambda v: f(jnp.asarray(v, jnp.result_type(float))), p)
