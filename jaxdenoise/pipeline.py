"""Demodulate -> filter -> remodulate, the frame-level wrapper every classical method uses.

Filtering the illumination (colour divided by the first-hit albedo) instead of the colour keeps
texture detail out of the filter's reach (Zimmer et al. 2015; Schied et al. 2017, Sec. 4).
Where the albedo is (nearly) zero, on emitters, misses and black surfaces, the colour is left
undivided, and the same mask is used to remodulate, so the round trip is exact there too.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp

from .color import LUMA
from .denoiser import Denoised
from .frame import Frame
from .xla import sum_slices

ALBEDO_EPS = 1e-3  # albedo below this (per channel) is treated as "no albedo"


def _safe_albedo(albedo):
    ok = albedo > ALBEDO_EPS
    return ok, jnp.where(ok, albedo, 1.0)


def demodulate(color, albedo, variance=None):
    """Colour / albedo where albedo > ALBEDO_EPS, else colour, (H, W, 3) -> (H, W, 3).

    The luminance variance (H, W, 1), when given, is divided by the squared luminance of the
    divisor (an approximation: the buffers carry luminance variance only). Returns
    (illumination, variance or None)."""
    _, a = _safe_albedo(albedo)
    illum = color / a
    if variance is None:
        return illum, None
    return illum, variance / _luminance_sq(albedo)


def remodulate(illum, albedo):
    """The inverse of ``demodulate``: illumination x albedo where albedo > ALBEDO_EPS."""
    _, a = _safe_albedo(albedo)
    return illum * a


FilterFn = Callable[[jnp.ndarray, Optional[jnp.ndarray], Frame], Any]


def _at_least_float32(a):
    """Half-precision floats (an EXR's HALF channels) as float32, other arrays as they are: the
    demodulation's quotient and the remodulation would otherwise round to float16."""
    a = jnp.asarray(a)
    if jnp.issubdtype(a.dtype, jnp.floating) and jnp.finfo(a.dtype).bits < 32:
        return a.astype(jnp.float32)
    return a


def _luminance_sq(albedo):
    _, a = _safe_albedo(albedo)
    lum = sum(LUMA[i] * a[..., i:i + 1] for i in range(3))
    return lum * lum


def filter_frame(frame: Frame, filter_fn: FilterFn, *, demod: bool = True, split: bool = True,
                 need_variance: bool = False) -> Denoised:
    """Denoise one frame with ``filter_fn(image, variance, frame)`` ((H, W, 3) each), which
    returns the filtered image, or (image, filtered variance (H, W, 1)).

    When the frame has both ``direct`` and ``indirect`` (and ``split``), each is filtered on its
    own (with ``direct_variance`` / ``indirect_variance``) and the results summed; otherwise the
    colour is filtered with ``variance``. With ``need_variance`` the split also requires both
    split variances (else the colour and its variance are filtered). With ``demod`` and an
    albedo buffer, each image is demodulated first and remodulated after; a filtered variance
    is remodulated by the squared luminance of the albedo, and the variances of the two halves
    of a split add (their noise is independent).
    """
    frame = jax.tree.map(_at_least_float32, frame)
    have_split = frame.direct is not None and frame.indirect is not None
    if need_variance:
        have_split = (have_split and frame.direct_variance is not None
                      and frame.indirect_variance is not None)
    albedo = jnp.asarray(frame.albedo) if demod and frame.albedo is not None else None

    def one(image, var):
        if albedo is not None:
            image, var = demodulate(image, albedo, var)
        out = filter_fn(image, var, frame)
        out, vout = out if isinstance(out, tuple) else (out, None)
        if albedo is None:
            return out, vout
        return remodulate(out, albedo), None if vout is None else vout * _luminance_sq(albedo)

    if not (split and have_split):
        return Denoised(*one(jnp.asarray(frame.color), frame.variance))
    # Direct and indirect through one vmapped filter: one compiled filter body, not two.
    images = jnp.stack([jnp.asarray(frame.direct), jnp.asarray(frame.indirect)])
    variances = None
    if frame.direct_variance is not None and frame.indirect_variance is not None:
        variances = jnp.stack([jnp.asarray(frame.direct_variance),
                               jnp.asarray(frame.indirect_variance)])
    out, vout = jax.vmap(one)(images, variances)
    return Denoised(sum_slices(out, 0), None if vout is None else sum_slices(vout, 0))
