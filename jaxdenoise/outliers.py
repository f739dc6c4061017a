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

``add_fireflies`` makes such outliers on purpose, for training learned denoisers on them: a
renderer's fireflies are rare in any one set of training renders, and a net that never saw one
where its guides cut a pixel off from its neighbours (a glass object's silhouette) keeps it.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .color import luminance

__all__ = ["CORE", "FIREFLY_GAIN", "MEAN_FLOOR", "add_fireflies", "clamp_outliers",
           "outlier_scale", "window_sum"]

MEAN_FLOOR = 1e-4
CORE = 1  # radius of the core left out of the reference mean (module note)


def window_sum(x, radius: int):
    """Sum of (H, W) ``x`` over each pixel's (2 radius + 1)^2 window, cut at the borders."""
    h, w = x.shape
    p = jnp.pad(x, radius)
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


FIREFLY_GAIN = (4.0, 128.0)  # the range of a made firefly's excess over its neighbourhood


def add_fireflies(frame, rng: np.random.Generator, rate: float, gain=FIREFLY_GAIN):
    """``frame`` (a ``Frame`` of numpy arrays) with fireflies added: each pixel with probability
    ``rate`` gains the excess e = g m, m the mean colour of its 3 x 3 window (floored at
    ``MEAN_FLOOR``) and g log-uniform in ``gain``, as one bright path adds it to a pixel mean.
    The excess goes to the indirect light where the frame has the split (the bright rare paths
    are indirect ones), and its luminance squared to the variances there are: an outlier
    sample adds about the square of what it moves the mean by to the variance of the mean."""
    color = np.asarray(frame.color, np.float32)
    h, w, _ = color.shape
    hit = rng.random((h, w)) < rate
    if not hit.any():
        return frame
    p = np.pad(color, ((1, 1), (1, 1), (0, 0)), mode="edge")
    mean = sum(p[dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)) / 9.0
    g = np.exp(rng.uniform(np.log(gain[0]), np.log(gain[1]), (h, w, 1)))
    excess = np.where(hit[..., None], g * np.maximum(mean, MEAN_FLOOR), 0.0).astype(np.float32)
    ev = (np.asarray(luminance(excess)) ** 2)[..., None].astype(np.float32)
    out = {"color": color + excess}
    if frame.indirect is not None:
        out["indirect"] = np.asarray(frame.indirect, np.float32) + excess
    for name in ("variance", "indirect_variance"):
        v = getattr(frame, name)
        if v is not None and (name == "variance" or frame.indirect is not None):
            out[name] = np.asarray(v, np.float32) + ev
    return frame._replace(**out)
