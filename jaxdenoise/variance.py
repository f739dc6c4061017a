"""A per-pixel variance estimated from the image itself, for files that carry none (Cycles).

``estimate_variance(frame)`` is the spatial estimate of the luminance moments of SVGF (Schied
et al. 2017, Sec. 4.2, used there when the temporal history is short): over a small window the
first and second moments of luminance are averaged with edge-stopping weights from the normal,
depth and albedo buffers, and their difference is the variance. Neighbouring pixel means of one
surface are independent estimates of nearly the same value, so their spread estimates the
variance of a pixel *mean* directly (what ``Frame.variance`` holds), whatever the spp. The
window's own spread of the signal (shading gradients, textures the guides miss) inflates it;
``studies.cross_renderer`` measures it against Mitsuba's sample variance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .color import LUMA_F32
from .frame import Frame
from .xla import jit, sum_slices

__all__ = ["estimate_variance", "buffer_sets", "RADIUS"]

RADIUS = 1  # the default window's radius: an output pixel reads the inputs within it


def _shifted(img, r: int):
    """Every (dy, dx) shift of ``img`` (H, W, C) within radius r, zero-padded: a list of arrays."""
    h, w = img.shape[:2]
    pad = jnp.pad(img, ((r, r), (r, r), (0, 0)))
    return [pad[r + dy:r + dy + h, r + dx:r + dx + w] for dy in range(-r, r + 1)
            for dx in range(-r, r + 1)]


def estimate_variance(frame: Frame, *, radius: int = RADIUS, sigma_n: float = 128.0,
                      sigma_depth: float = 0.05, sigma_albedo: float = 0.1) -> jax.Array:
    """Variance of the pixel mean of luminance, (H, W, 1), from the image's spatial moments.

    The window is (2 radius + 1)^2 pixels; the default 3x3 is SVGF's own spatial window and gave
    SVGF's filter its lowest error among radii 1-3 on the cross-renderer set (wider windows
    take in more of the signal's own variation and overestimate).

    Weights of a neighbour q of pixel p (each factor only when the frame has its buffer):
    ``max(0, n_p . n_q) ** sigma_n`` (SVGF's normal weight),
    ``exp(-|z_p - z_q| / (sigma_depth |z_p| + 1e-6))`` (a relative depth difference, so depth
    may be in any unit) and ``exp(-|a_p - a_q|^2 / (2 sigma_albedo^2))`` (keeps texture edges out
    of the spread). With m1, m2 the weighted means of luminance and its square (taken about
    the pixel's own luminance, which leaves the variance as it is), the variance is
    ``(m2 - m1^2) n / (n - 1)``, n = (sum w)^2 / sum w^2 the window's effective size. Luminance is
    scaled by the power of two just above its image maximum before squaring, so the result
    stays finite up to float32's range (it is clipped there); a power of two scales every
    float exactly, so the result does not depend on which one (a tile of the image, with its own
    maximum, gets the image's values, ``jaxdenoise.tiles``; values 2^126 below the maximum
    underflow). A pixel with no neighbour of
    weight > 0 gets 0. Pure and jittable.
    """
    y = jnp.asarray(frame.color, jnp.float32) @ LUMA_F32
    top = jnp.maximum(jnp.max(jnp.abs(y)), 1e-30)
    scale = jax.lax.stop_gradient(jnp.ldexp(jnp.float32(1), jnp.frexp(top)[1]))
    y = (y / scale)[..., None]
    guides = []
    if frame.normal is not None:
        n = jnp.asarray(frame.normal, jnp.float32)
        guides.append(lambda nq, p=n: jnp.maximum(sum_slices(p * nq, -1, keepdims=True), 0)
                      ** sigma_n)
    if frame.depth is not None:
        z = jnp.asarray(frame.depth, jnp.float32)
        guides.append(lambda zq, p=z: jnp.exp(-jnp.abs(p - zq) / (sigma_depth * jnp.abs(p)
                                                                 + 1e-6)))
    if frame.albedo is not None:
        a = jnp.asarray(frame.albedo, jnp.float32)
        guides.append(lambda aq, p=a: jnp.exp(-sum_slices((p - aq) ** 2, -1, keepdims=True)
                                              / (2 * sigma_albedo ** 2)))
    bufs = [g for g in (frame.normal, frame.depth, frame.albedo) if g is not None]
    shifted = [_shifted(jnp.asarray(b, jnp.float32), radius) for b in bufs]
    inside = _shifted(jnp.ones_like(y), radius)  # neighbours outside the image weigh 0
    sw = sw2 = pairs = m1 = m2 = 0.0
    for k, yq in enumerate(_shifted(y, radius)):
        w = inside[k]
        for weight, sh in zip(guides, shifted):
            w = w * weight(sh[k])
        d = yq - y  # about the pixel's own luminance: exactly 0 on a constant image
        pairs = pairs + w * sw  # sum of w_j w_k over j < k
        sw, sw2 = sw + w, sw2 + w * w
        m1, m2 = m1 + w * d, m2 + w * d * d
    m1, m2 = m1 / sw, m2 / sw
    # n / (n - 1) with n = sw^2 / sw2, n - 1 = 2 pairs / sw2: a sum of non-negative terms,
    # where sw^2 / sw2 - 1 cancels to rounding noise when the neighbours weigh little
    var = jnp.maximum(m2 - m1 * m1, 0) * (sw * sw) / jnp.maximum(2 * pairs, 1e-6 * sw2)
    big = jnp.finfo(jnp.float32).max
    return jnp.where(var > 0, jnp.minimum(var * scale * scale, big), 0).astype(jnp.float32)


_estimate = jit(estimate_variance)


def buffer_sets(frame: Frame) -> list[Frame]:
    """``frame`` as files with fewer buffers would give it, for training learned denoisers on
    whatever a file carries: as it is (its variance estimated where it has none, as
    ``api.complete`` does), without the direct/indirect split if it has one, and with an
    estimated instead of its own variance if it has one. Arrays are numpy."""
    if frame.variance is None:
        return [frame._replace(variance=np.asarray(_estimate(frame)))]
    out = [frame]
    plain = frame._replace(direct=None, indirect=None, direct_variance=None,
                           indirect_variance=None)
    if frame.direct is not None:
        out.append(plain)
    out.append(plain._replace(variance=np.asarray(_estimate(frame))))
    return out
