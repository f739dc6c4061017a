"""Outlier (firefly) clamping before a filter.

A firefly is one sample of a rare, bright path (a caustic seen through glass at 1 spp): its
pixel holds the path's whole contribution, tens to hundreds of times its neighbours', while the
expected value it estimates is spread thinly over far more pixels than any kernel reaches. A
filter can keep it (a bright dot) or spread it over its footprint (a bright blotch); either
costs more error than removing the excess, which is what production denoisers do in effect.

``outlier_scale`` / ``clamp_outliers`` scale a pixel down to ``k`` times the mean luminance of its
(2 radius + 1)^2 window (the pixel itself left out, the window cut at the image's borders)
where it is brighter than that. The test is relative, so it does not depend on the image's
units, except where the neighbours are (nearly) black: the local mean is floored at
``MEAN_FLOOR`` (in the image's units). Every pixel depends on its window only, so a tiled
frame gives the whole frame's result. With k of tens, highlights of two or more pixels keep
their values (their neighbours raise the mean), and at higher spp fireflies fall under the
threshold by themselves. The clamp removes energy: the result is biased where it acts.
"""

from __future__ import annotations

import jax.numpy as jnp

from .color import luminance

__all__ = ["MEAN_FLOOR", "clamp_outliers", "outlier_scale", "window_sum"]

MEAN_FLOOR = 1e-4


def window_sum(x, radius: int):
    """Sum of (H, W) ``x`` over each pixel's (2 radius + 1)^2 window, cut at the borders."""
    h, w = x.shape
    p = jnp.pad(x, radius)
    rows = sum(p[dy:dy + h] for dy in range(2 * radius + 1))
    return sum(rows[:, dx:dx + w] for dx in range(2 * radius + 1))


def outlier_scale(color, k: float, radius: int = 3):
    """(H, W, 1) factors in (0, 1] that bring each pixel of (H, W, C) ``color`` whose luminance
    exceeds ``k`` times its window's mean (module note) down to that; 1 elsewhere."""
    if k <= 0 or radius < 1:
        raise ValueError(f"outlier clamping needs k > 0 and radius >= 1, got {k} and {radius}")
    y = jnp.maximum(luminance(color), 0.0)
    count = window_sum(jnp.ones_like(y), radius) - 1.0
    mean = (window_sum(y, radius) - y) / jnp.maximum(count, 1.0)
    limit = k * jnp.maximum(mean, MEAN_FLOOR)
    over = (y > limit) & (count > 0)
    return jnp.where(over, limit / jnp.where(over, y, 1.0), 1.0)[..., None]


def clamp_outliers(color, k: float, radius: int = 3, variance=None):
    """(``color`` (H, W, C) with its outliers scaled down by ``outlier_scale``, ``variance``
    (H, W, 1) scaled by the square of the same factor, as for scaled samples, or None)."""
    s = outlier_scale(color, k, radius)
    return color * s, None if variance is None else variance * (s * s)
