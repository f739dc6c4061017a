"""Network inputs, as Bako et al. 2017 (KPCN, Sec. 4.1) prepare them, adapted to our AOVs.

The paper splits the image into a diffuse part (divided by albedo) and a specular part (log
transformed); our tracer splits direct from indirect light instead, so both are demodulated by
the first-hit albedo (``pipeline.demodulate``: left undivided where albedo is zero) and each is
filtered by its own predicted kernels. The network sees, per pixel (``N_FEATURES`` channels):

  log(1 + direct / albedo) (3), log(1 + indirect / albedo) (3), albedo (3), normal (3),
  relative depth (1), the variances of the two log images (2, first-order: var / (1 + L)^2),
  and the horizontal and vertical image gradients of the direct and indirect log luminance,
  albedo, normal and depth (2 x 9).

Depth is divided by the mean depth of the hits of the frame (misses: 0), so the inputs do not
depend on the scene's units. Frames without the direct/indirect split (other renderers) are
treated as all-direct, with ``variance`` (or zero) as its variance.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxdenoise.color import LUMA
from jaxdenoise.frame import Frame
from jaxdenoise.pipeline import demodulate

__all__ = ["N_FEATURES", "MISS_FRACTION", "split_images", "features", "guides"]

N_FEATURES = 33
MISS_FRACTION = 0.99  # depth at or above this fraction of the frame's maximum counts as a miss


def _lum(x):
    return sum(LUMA[i] * x[..., i:i + 1] for i in range(3))


def split_images(frame: Frame):
    """(images (2, H, W, 3), variances (2, H, W, 1)) of the demodulated direct and indirect
    light (see the module note for frames without the split)."""
    albedo = jnp.asarray(frame.albedo)
    if frame.direct is not None and frame.indirect is not None:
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


def _gradients(x):
    """Forward differences along x and y (zero at the last column / row), (H, W, 2C)."""
    gx = jnp.pad(x[:, 1:] - x[:, :-1], ((0, 0), (0, 1), (0, 0)))
    gy = jnp.pad(x[1:] - x[:-1], ((0, 1), (0, 0), (0, 0)))
    return jnp.concatenate([gx, gy], -1)


def features(frame: Frame, images=None, variances=None):
    """(H, W, N_FEATURES) raw (unnormalised) network inputs of ``frame``."""
    frame.require("albedo", "normal", "depth")
    if images is None:
        images, variances = split_images(frame)
    logs = jnp.log1p(jnp.maximum(images, 0.0))                       # (2, H, W, 3)
    lum = jnp.concatenate([_lum(jnp.maximum(images[0], 0)), _lum(jnp.maximum(images[1], 0))], -1)
    logvar = jnp.maximum(variances[..., 0], 0.0) / (1.0 + jnp.moveaxis(lum, -1, 0)) ** 2
    depth = jnp.asarray(frame.depth)
    hit = depth < MISS_FRACTION * jnp.max(depth)
    mean = jnp.sum(jnp.where(hit, depth, 0.0)) / jnp.maximum(jnp.sum(hit), 1)
    depth = jnp.where(hit, depth / jnp.maximum(mean, 1e-6), 0.0)
    albedo, normal = jnp.asarray(frame.albedo), jnp.asarray(frame.normal)
    loglum = jnp.stack([_lum(logs[0])[..., 0], _lum(logs[1])[..., 0]], -1)
    grads = _gradients(jnp.concatenate([loglum, albedo, normal, depth], -1))
    return jnp.concatenate([logs[0], logs[1], albedo, normal, depth,
                            jnp.moveaxis(logvar, 0, -1), grads], -1)


def guides(feats):
    """The guides of guided kernels (``apply``), sliced from raw ``features`` (.., H, W, F):
    normal (3) and relative depth (1)."""
    return {"normal": feats[..., 9:12], "depth": feats[..., 12:13]}
