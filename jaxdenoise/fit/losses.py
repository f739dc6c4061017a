"""Fitting losses, each written once in residual form.

A loss is ``mean(residual(x, ref) ** 2)``: the least-squares solvers (Levenberg-Marquardt,
Gauss-Newton, Dogleg) take the residuals, the minimisers (L-BFGS, BFGS) their mean square, so the
two forms cannot drift apart. The residuals are per pixel and channel, (..., H, W, C).

- ``relmse``: (x - r) / sqrt(r^2 + 0.01), whose mean square is the relMSE of the project's
  metrics (Rousselle et al. 2011, "Adaptive sampling and reconstruction using greedy error
  minimization", eq. 3 with eps = 0.01); tests/test_fit.py checks it equals
  ``jaxdenoise.metrics.relmse``, which has no per-pixel form.
- ``mse``: x - r.
- ``l1``: d / (d^2 + eps^2)^(1/4) with d = x - r, whose square d^2 / sqrt(d^2 + eps^2) is a smooth
  |d| (within eps = 1e-3 of it), so that L1 has a residual form with a finite Jacobian at d = 0.
- ``tonemapped_mse``: tonemap(x) - tonemap(r), with ``jaxdenoise.tonemap.tonemap`` (the operator
  of the PNGs and of PSNR).
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxdenoise.metrics import RELMSE_EPS

L1_EPS = 1e-3
LOSSES = ("relmse", "mse", "l1", "tonemapped_mse")


def residual(x, ref, loss: str = "relmse"):
    """Per-pixel residuals of ``x`` against ``ref`` (same shape), whose mean square is the loss."""
    if loss == "relmse":
        return (x - ref) * jnp.reciprocal(jnp.sqrt(ref * ref + RELMSE_EPS))
    if loss == "mse":
        return x - ref
    if loss == "l1":
        d = x - ref
        return d * (d * d + L1_EPS ** 2) ** -0.25
    if loss == "tonemapped_mse":
        from jaxdenoise.tonemap import tonemap
        return tonemap(x) - tonemap(ref)
    raise ValueError(f"unknown loss {loss!r}; known: {', '.join(LOSSES)}")


def value(x, ref, loss: str = "relmse"):
    """The scalar loss: mean over every pixel and channel of ``residual(x, ref, loss) ** 2``."""
    return jnp.mean(jnp.square(residual(x, ref, loss)))
