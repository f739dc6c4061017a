"""The ideal linear filter of a support, by brute force (per-pixel ridge least squares).

Given N noisy images X_n of one scene (independent seeds) and references R_n (one shared
reference, or one per image), for every pixel p find the (2r+1)^2 tap weights w_p of the
linear filter y_n(p) = sum_k w_pk X_n(p + o_k) (one weight per tap, shared by the channels)
that minimise

    sum_{n,c} s_nc(p)^2 (sum_k w_pk X_n(p + o_k, c) - R_n(p, c))^2 + lam_p |w_p|^2,
    lam_p = max(ridge, RIDGE_MIN) trace(A_p^T A_p) / K    (A_p: the (N C, K) design matrix at p),

i.e. w_p = (A_p^T A_p + lam_p I)^-1 A_p^T b_p: ridge regression (Hoerl & Kennard 1970) per pixel,
the ridge relative to the data's scale so that it means the same at any brightness. The row
scale s is 1 for the MSE and 1 / sqrt(R_n(p, c)^2 + 0.01) for the relMSE (the residual of
``jaxdenoise.fit.losses``), so the weights minimise the loss that is reported. The floor
RIDGE_MIN keeps pixels solvable where taps coincide (the borders, where edge pixels repeat) or
the data are zero, instead of returning NaN. On the
images it was solved on, no linear filter of that support with per-pixel weights does better
(up to the ridge): it is the lower bound of linear filters, and its weight maps show what an
ideal filter does near edges. Weights may be negative and need not sum to one.

Taps are listed in row-major order of (dy, dx) in [-r, r]^2; pixels outside the image repeat
the nearest edge pixel. Solving is vmapped over the pixels of a chunk of rows and jitted once;
memory is bounded by ``chunk_rows`` rows of N (2r+1)^2 C values.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.metrics import RELMSE_EPS
from jaxdenoise.progress import Progress
from jaxdenoise.xla import jit


RIDGE_MIN = 1e-6


class IdealResult(NamedTuple):
    """weights (H, W, K); filtered (N, H, W, C) the noisy images filtered with them."""

    weights: jax.Array
    filtered: jax.Array
    radius: int
    ridge: float


def _offsets(radius: int):
    return [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]


def neighbourhoods(padded, y0: int, rows: int, width: int, radius: int):
    """Tap values of rows [y0, y0 + rows): padded (N, H + 2r, W + 2r, C) -> (N, rows, W, C, K)."""
    taps = [jax.lax.dynamic_slice_in_dim(padded, y0 + radius + dy, rows, axis=1)
            [:, :, radius + dx:radius + dx + width] for dy, dx in _offsets(radius)]
    return jnp.stack(taps, axis=-1)


def _pad(images, radius: int):
    return jnp.pad(images, ((0, 0), (radius, radius), (radius, radius), (0, 0)), mode="edge")


def _row_scale(refs, loss: str):
    """s of the module docstring, shaped like refs (N|1, H, W, C)."""
    if loss == "mse":
        return jnp.ones_like(refs)
    if loss == "relmse":
        return jax.lax.rsqrt(refs * refs + RELMSE_EPS)
    raise ValueError(f"unknown loss {loss!r}; the ideal filter minimises 'mse' or 'relmse'")


@functools.partial(jit, static_argnames=("rows", "radius", "loss"))
def _solve_rows(padded, refs, y0, ridge, *, rows: int, radius: int, loss: str):
    n, _, wp, c = padded.shape
    w = wp - 2 * radius
    a = neighbourhoods(padded, y0, rows, w, radius)                    # (N, rows, W, C, K)
    b = jax.lax.dynamic_slice_in_dim(refs, y0, rows, axis=1)           # (N|1, rows, W, C)
    scale = _row_scale(b, loss)
    a = a * scale[..., None]
    b = jnp.broadcast_to(b * scale, (n, rows, w, c))
    ata = jnp.einsum("nywck,nywcl->ywkl", a, a)
    atb = jnp.einsum("nywck,nywc->ywk", a, b)
    k = ata.shape[-1]
    lam = jnp.maximum(ridge, RIDGE_MIN) * jnp.trace(ata, axis1=-2, axis2=-1) / k + 1e-30
    eye = jnp.eye(k, dtype=ata.dtype)

    def solve(m, v, l):
        return jnp.linalg.solve(m + l * eye, v)

    return jax.vmap(jax.vmap(solve))(ata, atb, lam)                    # (rows, W, K)


def ideal_linear_filter(noisy, reference, *, radius: int = 2, ridge: float = 1e-4,
                        loss: str = "mse", chunk_rows: int = 16,
                        quiet: bool = True) -> IdealResult:
    """Per-pixel ridge least-squares weights mapping N noisy images to the reference.

    Args:
      noisy: (N, H, W, C) independent noisy images of one scene (e.g. the tracer's seeds).
      reference: (H, W, C) shared reference, or (N, H, W, C) one target per image.
      radius: support (2 radius + 1)^2.
      ridge: relative ridge (see the module docstring; at least RIDGE_MIN).
      loss: 'mse' or 'relmse', the loss the weights minimise.
      chunk_rows: rows solved per jitted call (memory bound: about
        N chunk_rows W C (2 radius + 1)^2 float32 values).
    """
    x = np.asarray(noisy, np.float32)
    r = np.asarray(reference, np.float32)
    if x.ndim != 4:
        raise ValueError(f"noisy must be (N, H, W, C), got shape {x.shape}")
    if r.ndim == 3:
        r = r[None]
    if r.shape[1:] != x.shape[1:] or r.shape[0] not in (1, x.shape[0]):
        raise ValueError(f"reference shape {r.shape} does not match noisy {x.shape}")
    for name, a in (("noisy", x), ("reference", r)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} has {int((~np.isfinite(a)).sum())} NaN or Inf value(s)")
    if radius < 0 or ridge < 0 or chunk_rows < 1:
        raise ValueError("need radius >= 0, ridge >= 0 and chunk_rows >= 1")
    _row_scale(jnp.zeros(1), loss)  # an unknown loss is named before any work
    n, h, w, c = x.shape
    rows = min(chunk_rows, h)
    hp = -(-h // rows) * rows  # pad rows to whole chunks; extra rows are dropped
    padded = _pad(jnp.asarray(np.pad(x, ((0, 0), (0, hp - h), (0, 0), (0, 0)), mode="edge")),
                  radius)
    refs = jnp.asarray(np.pad(r, ((0, 0), (0, hp - h), (0, 0), (0, 0)), mode="edge"))
    out = []
    with Progress(hp // rows, "ideal linear filter", quiet=quiet) as bar:
        for y0 in range(0, hp, rows):
            out.append(_solve_rows(padded, refs, y0, ridge, rows=rows, radius=radius, loss=loss))
            bar.update(1)
    weights = jnp.concatenate(out, axis=0)[:h]
    return IdealResult(weights, apply_linear(x, weights, radius), radius, ridge)


@functools.partial(jit, static_argnames=("radius",))
def _apply(images, weights, radius: int):
    n, h, w, c = images.shape
    a = neighbourhoods(_pad(images, radius), 0, h, w, radius)          # (N, H, W, C, K)
    return jnp.einsum("nywck,ywk->nywc", a, weights)


def apply_linear(images, weights, radius: int):
    """Filter (H, W, C) or (N, H, W, C) images with per-pixel tap weights (H, W, (2r+1)^2)."""
    x = jnp.asarray(images, jnp.float32)
    single = x.ndim == 3
    x = x[None] if single else x
    k = (2 * radius + 1) ** 2
    if weights.shape != (*x.shape[1:3], k):
        raise ValueError(f"weights shape {weights.shape} does not fit images {x.shape} with "
                         f"radius {radius} (expected {(*x.shape[1:3], k)})")
    y = _apply(x, jnp.asarray(weights, jnp.float32), radius)
    return y[0] if single else y
