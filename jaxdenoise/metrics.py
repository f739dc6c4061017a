"""Image error metrics (jnp, jittable, differentiable), each a mean over pixels and channels.

- ``relmse``: mean((x - r)^2 / (r^2 + 0.01)), the relative MSE of Rousselle et al. 2011/2012,
  on linear HDR values.
- ``mse``: mean((x - r)^2) on linear HDR values.
- ``psnr``: 10 log10(1 / MSE) of the tonemapped images (``jaxdenoise.tonemap``), capped at
  100 dB (MSE floored at 1e-10) so identical images give a finite number.
- ``ssim``: Wang et al. 2004, eq. 13, with an 11x11 Gaussian window (sigma 1.5),
  C1 = (0.01)^2, C2 = (0.03)^2, on the tonemapped images, per channel, averaged.
"""

from __future__ import annotations

import jax.numpy as jnp

from .tonemap import tonemap

RELMSE_EPS = 0.01


def _pair(x, ref):
    x, ref = jnp.asarray(x), jnp.asarray(ref)
    if x.shape != ref.shape:
        raise ValueError(f"image shape {x.shape} differs from reference shape {ref.shape}")
    return x, ref


def relmse(x, ref, eps: float = RELMSE_EPS):
    """Relative MSE mean((x - r)^2 / (r^2 + eps)) over all pixels and channels."""
    x, ref = _pair(x, ref)
    return jnp.mean((x - ref) ** 2 / (ref * ref + eps))


def mse(x, ref):
    """Mean squared error over all pixels and channels (linear values)."""
    x, ref = _pair(x, ref)
    return jnp.mean((x - ref) ** 2)


def psnr(x, ref, exposure=0.0):
    """PSNR in dB of the tonemapped images (peak 1), capped at 100 dB."""
    x, ref = _pair(x, ref)
    err = jnp.mean((tonemap(x, exposure) - tonemap(ref, exposure)) ** 2)
    return 10.0 * jnp.log10(1.0 / jnp.maximum(err, 1e-10))


def _gauss_blur(a, sigma=1.5, radius=5):
    """Separable normalised Gaussian blur of (..., H, W) with edge clamping."""
    k = jnp.exp(-0.5 * (jnp.arange(-radius, radius + 1) / sigma) ** 2)
    k = k / k.sum()
    h, w = a.shape[-2:]
    pad = [(0, 0)] * (a.ndim - 2)
    p = jnp.pad(a, pad + [(0, 0), (radius, radius)], mode="edge")
    a = sum(k[i] * p[..., :, i:i + w] for i in range(2 * radius + 1))
    p = jnp.pad(a, pad + [(radius, radius), (0, 0)], mode="edge")
    return sum(k[i] * p[..., i:i + h, :] for i in range(2 * radius + 1))


def ssim(x, ref, exposure=0.0):
    """Mean SSIM of the tonemapped images, (H, W, C) each (or batched (..., H, W, C))."""
    x, ref = _pair(x, ref)
    a = jnp.moveaxis(tonemap(x, exposure), -1, -3)
    b = jnp.moveaxis(tonemap(ref, exposure), -1, -3)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    mu_a, mu_b = _gauss_blur(a), _gauss_blur(b)
    saa = _gauss_blur(a * a) - mu_a * mu_a
    sbb = _gauss_blur(b * b) - mu_b * mu_b
    sab = _gauss_blur(a * b) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (saa + sbb + c2))
    return jnp.mean(s)
