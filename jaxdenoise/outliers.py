"""Outlier (firefly) clamping before a filter.

A firefly is one sample of a rare, bright path (a caustic seen through glass at 1 spp): its
pixel holds the path's whole contribution, tens to hundreds of times its neighbours', while the
expected value it estimates is spread thinly over far more pixels than any kernel reaches. A
filter can keep it (a bright dot) or spread it over its footprint (a bright blotch); either
costs more error than removing the excess, which is what production denoisers do in effect.

``outlier_scale`` / ``clamp_outliers`` scale a pixel down to ``k`` times the mean luminance of the
ring around it (its (2 radius + 1)^2 window without the 3 x 3 core around it, cut at the image's
borders) where it is brighter than that. The core is left out because fireflies come in small
clusters: at 1 spp two bright paths through neighbouring pixels, each of which would raise the
other's window mean enough to pass. What tells such a cluster from a small real highlight
(the reflection of a lamp, a lamp a few pixels wide) is its shape: a pixel is clamped only where
at most one of its eight neighbours exceeds the same bound, so single fireflies and pairs go,
2 x 2 blocks, lines and larger bright areas stay. The test is relative, so it does not depend on
the image's units, except where the neighbours are (nearly) black: the ring's mean is floored
at ``MEAN_FLOOR`` (in the image's units). Every pixel depends on its window only, so a tiled
frame gives the whole frame's result. At higher spp fireflies fall under the threshold by
themselves. The clamp removes energy: the result is biased where it acts.
"""

from __future__ import annotations

import jax.numpy as jnp

from .color import luminance

__all__ = ["CORE", "MEAN_FLOOR", "clamp_outliers", "outlier_scale", "window_sum"]

MEAN_FLOOR = 1e-4
CORE = 1  # radius of the core left out of the reference mean (module note)


def window_sum(x, radius: int, mode: str = "constant"):
    """Sum of (H, W) ``x`` over each pixel's (2 radius + 1)^2 window, cut at the borders
    (``mode`` "constant") or with the border pixels repeated ("edge"), rows then columns."""
    h, w = x.shape
    p = jnp.pad(x, radius, mode=mode)
    rows = sum(p[dy:dy + h] for dy in range(2 * radius + 1))
    return sum(rows[:, dx:dx + w] for dx in range(2 * radius + 1))


def _neighbours_above(y, limit):
    """(H, W) count of each pixel's eight neighbours whose ``y`` exceeds the pixel's ``limit``."""
    h, w = y.shape
    p = jnp.pad(y, 1)  # zeros outside: never above a limit, which is positive
    return sum((p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w] > limit).astype(y.dtype)
               for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)


def outlier_scale(color, k: float, radius: int = 3):
    """(H, W, 1) factors in (0, 1] that bring each pixel of (H, W, C) ``color`` whose luminance
    exceeds ``k`` times the mean of its ring (module note), with at most one of its neighbours
    above the same bound, down to that bound; 1 elsewhere."""
    if k <= 0 or radius <= CORE:
        raise ValueError(f"outlier clamping needs k > 0 and radius > {CORE}, got {k} and "
                         f"{radius}")
    y = jnp.maximum(luminance(color), 0.0)
    ones = jnp.ones_like(y)
    count = window_sum(ones, radius) - window_sum(ones, CORE)
    mean = (window_sum(y, radius) - window_sum(y, CORE)) / jnp.maximum(count, 1.0)
    limit = k * jnp.maximum(mean, MEAN_FLOOR)
    over = (y > limit) & (count > 0) & (_neighbours_above(y, limit) <= 1)
    return jnp.where(over, limit / jnp.where(over, y, 1.0), 1.0)[..., None]


def clamp_outliers(color, k: float, radius: int = 3, variance=None):
    """(``color`` (H, W, C) with its outliers scaled down by ``outlier_scale``, ``variance``
    (H, W, 1) scaled by the square of the same factor, as for scaled samples, or None)."""
    s = outlier_scale(color, k, radius)
    return color * s, None if variance is None else variance * (s * s)
