"""Temporal anti-aliasing of the final image (Karis 2014; Salvi 2016; Yang et al. 2020).

Each frame (rendered with the camera's sub-pixel jitter) is blended into the reprojected
history: ``out = lerp(clip(history), current, a)`` with ``a = max(alpha, 1/(history_len+1))``
(so the first frames converge as a plain average) and ``a = 1`` where reprojection fails. The
history is first clipped towards the current 3x3 neighbourhood, which rejects stale history
(ghosting) at the price of some flicker: either the min/max box (Karis 2014, "clip" towards the
box centre rather than clamp per channel) or the variance box ``mean +- gamma * std`` (Salvi
2016). Clipping and blending happen on Reinhard-weighted colour ``x / (1 + lum(x))`` (Karis
2014), so one HDR firefly does not dominate the average, and by default in YCoCg (Karis 2014;
Salvi 2016): its axes separate luma from chroma, so the box hugs the neighbourhood's colours
more tightly than an RGB box aligned with no particular direction of the colour distribution.
The history is fetched with a Catmull-Rom filter (or bilinear taps) at the reprojected
position. An unsharp mask on the output (against the neighbourhood mean) is available and off
by default.

Jitter: a frame rendered with the camera's sub-pixel offset j (pixels; the tracer's
``jitter=True``: its pixel q sees the un-jittered image around q + j) comes with motion vectors
of the un-jittered cameras, so the history lives on the un-jittered pixel grid (Karis 2014).
``unjitter`` resamples the current frame onto that grid before it is blended: each output pixel
p takes the 3x3 jittered samples q = p + o, whose positions are o + j away, weighted by a
reconstruction kernel of that distance (``unjitter_weights``). Successive frames then add
samples at different sub-pixel positions of the same grid: the accumulated image is
supersampled instead of shifted back and forth.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..color import LUMA_F32 as _LUMA
from ..denoiser import Denoised, positive_leaf
from .base import Temporal
from .reproject import (Geometry, ReprojectConfig, geometry_of, reproject,
                        resample_catmull_rom)

__all__ = ["TAA", "TAAConfig", "TAAState", "taa_init", "taa_step", "neighbourhood_stats",
           "clip_to_box"]

# RGB -> YCoCg (Malvar and Sullivan 2003), rows Y, Co, Cg, and its exact inverse
# numpy constants: importing the module must not start JAX's runtime (a fork after it hangs)
_YCOCG = np.array([[0.25, 0.5, 0.25], [0.5, 0.0, -0.5], [-0.25, 0.5, -0.25]], np.float32)
_YCOCG_INV = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]], np.float32)


@dataclasses.dataclass(frozen=True)
class TAAConfig:
    """Static TAA settings.

    clip: "variance" (Salvi 2016), "minmax" (Karis 2014) or "none" (plain exponential average).
    tonemap: clip and blend on ``x / (1 + lum(x))`` (Karis 2014) instead of linear HDR.
    sharpen: apply the unsharp mask ``out + s (out - mean3x3(out))``, s = params["taa_sharpen"].
    history_cap: cap of the history length (so that alpha = max(alpha, 1/h) stays defined).
    history_filter: "catmull-rom" (sharper, Karis 2014) or "bilinear" fetch of the history;
      validity and history length come from the bilinear reprojection either way.
    color_space: "ycocg" or "rgb", the space of the neighbourhood box and the clip (the blend
      is linear, so its space does not matter). YCoCg by measurement (studies.temporal, 48x48
      sequences of 30 frames, SVGF + TAA): relMSE -5.5% on synthetic, -1.1% on thin, +2.2% on
      cornell against RGB, flicker lower on all three.
    unjitter: reconstruction kernel of the current frame on the un-jittered grid when a jitter
      is given: "bilinear" (tent of radius 1: the identity at zero jitter), "gaussian" (Karis
      2014's fit of a Blackman-Harris window, std 0.47 px; it also blurs at zero jitter) or
      "none" (blend the jittered frame as it is).
    reproject: consistency tests of the reprojection.
    """

    clip: str = "variance"
    tonemap: bool = True
    sharpen: bool = False
    history_cap: float = 64.0
    history_filter: str = "catmull-rom"
    color_space: str = "ycocg"
    unjitter: str = "bilinear"
    reproject: ReprojectConfig = ReprojectConfig()

    def __post_init__(self):
        if self.clip not in ("variance", "minmax", "none"):
            raise ValueError(f"clip must be 'variance', 'minmax' or 'none', got {self.clip!r}")
        if self.history_filter not in ("catmull-rom", "bilinear"):
            raise ValueError(f"history_filter must be 'catmull-rom' or 'bilinear', "
                             f"got {self.history_filter!r}")
        if self.color_space not in ("rgb", "ycocg"):
            raise ValueError(f"color_space must be 'rgb' or 'ycocg', got {self.color_space!r}")
        if self.unjitter not in ("bilinear", "gaussian", "none"):
            raise ValueError(f"unjitter must be 'bilinear', 'gaussian' or 'none', "
                             f"got {self.unjitter!r}")


class TAAState(NamedTuple):
    """color: (H, W, 3) history; history_len: (H, W); geom: Geometry of the previous frame."""

    color: jax.Array
    history_len: jax.Array
    geom: Geometry


def taa_init(color: jax.Array, geom: Geometry) -> TAAState:
    """An empty history (length 0 everywhere) of the shape of ``color`` (H, W, 3)."""
    h, w = color.shape[:2]
    return TAAState(jnp.zeros_like(color), jnp.zeros((h, w), color.dtype), geom)


def _taps3x3(x: jax.Array) -> jax.Array:
    """(H, W, C) -> (9, H, W, C): the 3x3 neighbours (row-major, dy outer), edges clamped."""
    h, w = x.shape[:2]
    xp = jnp.pad(x, ((1, 1), (1, 1), (0, 0)), mode="edge")
    return jnp.stack([xp[i:i + h, j:j + w] for i in range(3) for j in range(3)])


def neighbourhood_stats(x: jax.Array):
    """(H, W, C) -> mean, std, min, max over each pixel's 3x3 neighbourhood (edge-clamped)."""
    taps = _taps3x3(x)
    mean = jnp.mean(taps, axis=0)
    var = jnp.mean((taps - mean) ** 2, axis=0)  # two-pass: exactly 0 on flat neighbourhoods
    # sqrt has an infinite derivative at 0: flat neighbourhoods get std 0 with gradient 0
    std = jnp.where(var > 0, jnp.sqrt(jnp.where(var > 0, var, 1.0)), 0.0)
    return mean, std, jnp.min(taps, axis=0), jnp.max(taps, axis=0)


def unjitter_weights(jitter: jax.Array, kernel: str) -> jax.Array:
    """(2,) jitter (x, y) in pixels -> (9,) normalised weights of the 3x3 offsets o (row-major,
    dy outer) for the sample at distance o + jitter from the output pixel centre.

    "bilinear": (1 - |dx|)+ (1 - |dy|)+, linear interpolation at the pixel centre;
    "gaussian": exp(-|d|^2 / (2 * 0.47^2)) (Karis 2014, a Gaussian fit to Blackman-Harris).
    """
    o = jnp.arange(-1, 2, dtype=jnp.float32)
    dy = jnp.repeat(o, 3) + jitter[1]
    dx = jnp.tile(o, 3) + jitter[0]
    if kernel == "bilinear":
        w = jnp.maximum(1 - jnp.abs(dx), 0) * jnp.maximum(1 - jnp.abs(dy), 0)
    else:
        w = jnp.exp(-(dx * dx + dy * dy) / (2 * 0.47 ** 2))
    return w / jnp.sum(w)


def unjitter(color: jax.Array, jitter: jax.Array, kernel: str = "bilinear") -> jax.Array:
    """(H, W, C) jittered frame -> (H, W, C) estimate on the un-jittered pixel grid (edges
    clamped), with the weights of ``unjitter_weights``; |jitter| < 1 per axis (so that the
    3x3 taps hold the samples around each pixel centre)."""
    return jnp.einsum("t,thwc->hwc", unjitter_weights(jitter, kernel), _taps3x3(color))


def clip_to_box(history, centre, lo, hi):
    """Move ``history`` along the line to ``centre`` until it is inside [lo, hi] (Karis 2014).

    All (H, W, C); ``centre`` must lie in the box. Points already inside are unchanged.
    """
    half = 0.5 * (hi - lo)
    r = history - centre
    # per-channel ratio |r| / half; a channel with an empty extent is outside as soon as r != 0
    ratio = jnp.where(half > 0, jnp.abs(r) / jnp.where(half > 0, half, 1.0),
                      jnp.where(r != 0, jnp.inf, 0.0))
    m = jnp.max(ratio, axis=-1, keepdims=True)
    scale = jnp.where(m > 1, 1.0 / jnp.where(m > 1, m, 1.0), 1.0)
    return centre + r * scale


def _per_pixel(p):
    """A scalar or (H, W) parameter, shaped to broadcast against (H, W, C)."""
    p = jnp.asarray(p)
    return p[..., None] if p.ndim == 2 else p


def _to_blend(x, on):
    return x / (1.0 + jnp.maximum(x @ _LUMA, 0.0))[..., None] if on else x


def _from_blend(x, on):
    if not on:
        return x
    lum = jnp.clip(x @ _LUMA, 0.0, 1.0 - 1e-6)
    return x / (1.0 - lum)[..., None]


def _to_space(x, space):
    return x @ _YCOCG.T if space == "ycocg" else x


def _from_space(x, space):
    return x @ _YCOCG_INV.T if space == "ycocg" else x


def taa_step(state: TAAState, color: jax.Array, geom: Geometry, motion: jax.Array,
             params: dict, cfg: TAAConfig = TAAConfig(), jitter: jax.Array | None = None):
    """One TAA frame.

    Args:
      state: previous TAAState.
      color: (H, W, 3) this frame's (jittered, possibly denoised) colour.
      geom: this frame's Geometry; motion: (H, W, 2) un-jittered motion vectors (reproject).
      params: taa_alpha, taa_gamma, taa_sharpen (scalars or (H, W) maps).
      cfg: static settings.
      jitter: (2,) this frame's camera jitter (x, y) in pixels, or None (not jittered).

    Returns:
      (new_state, out) with out the (H, W, 3) anti-aliased colour.
    """
    rep = reproject(state.color, state.history_len, state.geom, geom, motion, cfg.reproject)
    cur = _to_blend(color, cfg.tonemap)
    # the box stays the one of the raw samples (Karis 2014); only the blended value is resampled
    cur_grid = cur if jitter is None or cfg.unjitter == "none" else unjitter(cur, jitter, cfg.unjitter)
    hist = rep.values
    if cfg.history_filter == "catmull-rom":
        hist = jnp.where(rep.valid[..., None],
                         resample_catmull_rom(state.color, motion, hist, state.geom, geom,
                                              cfg.reproject), hist)
    cs = cfg.color_space
    cur, cur_grid = _to_space(cur, cs), _to_space(cur_grid, cs)
    hist = _to_space(_to_blend(hist, cfg.tonemap), cs)
    mean, std, lo, hi = neighbourhood_stats(cur)
    if cfg.clip == "minmax":
        hist = clip_to_box(hist, mean, lo, hi)
    elif cfg.clip == "variance":
        g = _per_pixel(params["taa_gamma"])
        hist = clip_to_box(hist, mean, mean - g * std, mean + g * std)
    h = jnp.where(rep.valid, jnp.minimum(rep.history_len + 1.0, cfg.history_cap), 1.0)
    a = jnp.where(rep.valid, jnp.maximum(params["taa_alpha"], 1.0 / h), 1.0)[..., None]  # (H, W, 1)
    out = _from_space(a * cur_grid + (1 - a) * hist, cs)
    new_state = TAAState(_from_blend(out, cfg.tonemap), h, geom)
    if cfg.sharpen:
        s = _per_pixel(params["taa_sharpen"])
        out = jnp.maximum(out + s * (out - neighbourhood_stats(out)[0]), 0.0)
    return new_state, _from_blend(out, cfg.tonemap)


class TAA(Temporal):
    """TAA as a temporal denoiser: ``step(state, frame) -> (state, Denoised(color))`` on the
    frame's colour (the renderer's, or a spatial or temporal denoiser's output), undoing
    ``frame.jitter`` when the frame has one.

    Leaves: ``taa_alpha`` (blend weight of the new frame), ``taa_gamma`` (variance box width),
    ``taa_sharpen`` (unsharp mask strength, used with ``config.sharpen``)."""

    description = "temporal anti-aliasing: clipped exponential history (Karis 2014; Salvi 2016)"
    taa_alpha: jax.Array = eqx.field(default=0.1, converter=positive_leaf)
    taa_gamma: jax.Array = eqx.field(default=1.0, converter=positive_leaf)
    taa_sharpen: jax.Array = eqx.field(default=0.25, converter=positive_leaf)
    config: TAAConfig = eqx.field(static=True, default=TAAConfig())

    def init(self, frame) -> TAAState:
        return taa_init(jnp.asarray(frame.color), geometry_of(frame))

    def step(self, state: TAAState, frame):
        self.check(frame)
        state, color = taa_step(state, frame.color, geometry_of(frame), frame.motion,
                                self.parameters(), self.config, frame.jitter)
        return state, Denoised(color)
