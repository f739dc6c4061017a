"""Network inputs, as Bako et al. 2017 (KPCN, Sec. 4.1) prepare them, adapted to what any
renderer's file carries.

The paper splits the image into a diffuse part (divided by albedo) and a specular part (log
transformed); our tracer splits direct from indirect light instead, so both are demodulated by
the first-hit albedo (``pipeline.demodulate``: left undivided where albedo is zero) and each is
filtered by its own predicted kernels. Frames without the split (other renderers' files) are
treated as all-direct, with ``variance`` as its variance.

Every input is local (a pixel and its right and lower neighbours) and depends neither on the
scene's units nor on the space the normals are given in, so that files of Mitsuba (world-space
normals, distance along the ray), Cycles (camera-space normals) and our tracer look alike and
any tile of a frame gives the net the same inputs as the whole frame. Per pixel
(``N_FEATURES`` channels):

  log(1 + direct / albedo) (3), log(1 + indirect / albedo) (3), albedo (3), the variances of
  the two log images (2, first-order: var / (1 + L)^2), the horizontal and vertical differences
  of the direct and indirect log luminance (4) and of albedo (6), the normal dissimilarity
  1 - n_p . n_q to the right and lower neighbour (2), the log-depth differences to them (2,
  clipped to [-1, 1]; 1 where either pixel is a miss) and a miss flag (1).

A pixel is a miss (no surface) where its depth is not a positive finite number or its normal
is not a unit vector: Mitsuba and Cycles write depth 0 and normal 0 there, our tracer a far
depth and normal 0.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxdenoise.color import LUMA
from jaxdenoise.frame import Frame
from jaxdenoise.pipeline import demodulate
from jaxdenoise.xla import sum_slices

__all__ = [
    "MISS_LOG_DEPTH",
    "N_FEATURES",
    "N_GUIDES",
    "has_split",
    "features",
    "guide_dict",
    "guide_planes",
    "guides",
    "miss",
    "split_images",
]

N_FEATURES = 26
N_GUIDES = 4             # normal (3), log depth (1)
MISS_LOG_DEPTH = 40.0    # the log depth guide of a miss: far from every hit (e^40 units away)


def _lum(x):
    return sum(LUMA[i] * x[..., i:i + 1] for i in range(3))


def has_split(frame: Frame) -> bool:
    """Whether ``frame`` carries the direct/indirect split (else it is treated as all-direct)."""
    return frame.direct is not None and frame.indirect is not None


def split_images(frame: Frame):
    """(images (2, H, W, 3), variances (2, H, W, 1)) of the demodulated direct and indirect
    light (see the module note for frames without the split; a missing variance is zero)."""
    albedo = jnp.asarray(frame.albedo)
    if has_split(frame):
        parts = [(frame.direct, frame.direct_variance), (frame.indirect, frame.indirect_variance)]
    else:
        parts = [(frame.color, frame.variance), (jnp.zeros_like(frame.color), None)]
    imgs, vars_ = [], []
    for img, var in parts:
        img = jnp.asarray(img)
        var = jnp.zeros(img.shape[:-1] + (1,), img.dtype) if var is None else jnp.asarray(var)
        i, v = demodulate(img, albedo, var)
        imgs.append(i)
        vars_.append(v)
    return jnp.stack(imgs), jnp.stack(vars_)


def _next(x):
    """(right neighbour, lower neighbour) of every pixel of (H, W, C), the pixel itself at the
    last column / row (so differences there are 0)."""
    return (jnp.concatenate([x[:, 1:], x[:, -1:]], 1), jnp.concatenate([x[1:], x[-1:]], 0))


def miss(frame: Frame):
    """(H, W, 1) bool: pixels with no surface (module note)."""
    return _missed(jnp.asarray(frame.depth), jnp.asarray(frame.normal))


def _missed(depth, normal):
    unit = jnp.abs(sum_slices(normal * normal, -1, keepdims=True) - 1.0) < 0.5
    return ~(jnp.isfinite(depth) & (depth > 0) & unit)


def _log_depth(depth, missed):
    return jnp.where(missed, MISS_LOG_DEPTH, jnp.log(jnp.where(missed, 1.0, depth)))


def features(frame: Frame, images=None, variances=None):
    """(H, W, N_FEATURES) raw (unnormalised) network inputs of ``frame``."""
    frame.require("albedo", "normal", "depth")
    if images is None:
        images, variances = split_images(frame)
    logs = jnp.log1p(jnp.maximum(images, 0.0))                       # (2, H, W, 3)
    lum = jnp.concatenate([_lum(jnp.maximum(images[0], 0)), _lum(jnp.maximum(images[1], 0))], -1)
    logvar = jnp.maximum(variances[..., 0], 0.0) / (1.0 + jnp.moveaxis(lum, -1, 0)) ** 2
    albedo, normal = jnp.asarray(frame.albedo), jnp.asarray(frame.normal)
    missed = miss(frame)
    loglum = jnp.stack([_lum(logs[0])[..., 0], _lum(logs[1])[..., 0]], -1)
    la = jnp.concatenate([loglum, albedo], -1)
    diffs = [q - la for q in _next(la)]
    nd = [1.0 - sum_slices(normal * q, -1, keepdims=True) for q in _next(normal)]
    ld = _log_depth(jnp.asarray(frame.depth), missed)
    dd = [jnp.where(missed | mq, 1.0, jnp.clip(q - ld, -1.0, 1.0))
          for q, mq in zip(_next(ld), _next(missed))]
    return jnp.concatenate([logs[0], logs[1], albedo, jnp.moveaxis(logvar, 0, -1),
                            *diffs, *nd, *dd, missed.astype(logs.dtype)], -1)


def guides(frame: Frame):
    """(H, W, N_GUIDES) guides of guided kernels (``apply``): normal (3) and log depth (1,
    ``MISS_LOG_DEPTH`` at misses), so that guide distances are relative depth differences and
    do not depend on the normals' space."""
    return guide_planes(jnp.asarray(frame.depth), jnp.asarray(frame.normal))


def guide_planes(depth, normal):
    """``guides`` of depth (..., 1) and normal (..., 3) planes -> (..., N_GUIDES)."""
    missed = _missed(depth, normal)
    return jnp.concatenate([jnp.where(missed, 0.0, normal), _log_depth(depth, missed)], -1)


def guide_dict(g):
    """The guides' planes by name, from (.., H, W, N_GUIDES)."""
    return {"normal": g[..., :3], "depth": g[..., 3:4]}
