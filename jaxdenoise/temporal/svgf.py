"""Spatiotemporal variance-guided filtering, SVGF (Schied et al. 2017), one frame at a time.

Per frame: demodulate the colour by the albedo; reproject last frame's accumulated
illumination and luminance moments (``reproject``); blend them with this frame by an
exponential moving average (Sec. 4.1, alpha = max(alpha, 1/history)); estimate the luminance
variance from the moments, or spatially over 7x7 while the history is shorter than 4 frames
(Sec. 4.2); filter with the variance-guided à-trous wavelet filter of ``jaxdenoise.filters``
(Sec. 4.3, 5 levels), whose output after level ``feedback_level`` becomes next frame's history
(Sec. 4.1, "we use the output of the first wavelet iteration"); remodulate.

The spatial filtering is not implemented here: ``_atrous`` and ``_spatial_moments`` call the
filters module.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import filters as F
from ..denoiser import Denoised, positive_leaf
from ..pipeline import demodulate, remodulate
from .base import Temporal
from .reproject import Geometry, ReprojectConfig, geometry_of, reproject
from ..color import LUMA_F32 as _LUMA

__all__ = ["SVGF", "SVGFConfig", "SVGFState", "svgf_init", "svgf_step", "accumulate"]


@dataclasses.dataclass(frozen=True)
class SVGFConfig:
    """Static SVGF settings.

    levels: à-trous levels (0: temporal accumulation only, no spatial filter).
    feedback_level: index of the à-trous level whose output is fed back as the history;
      None feeds back the unfiltered temporal accumulation.
    history_cap: maximal history length (caps 1/history from below).
    spatial_frames: history lengths below this use the 7x7 spatial variance estimate.
    variance_boost: scale the spatial estimate by spatial_frames / history (the reference
      implementation's boost for young pixels).
    objectid: also stop the spatial filters (7x7 estimate and a-trous) at object-id changes
      when the frame has object ids. An extension of the paper, which filters illumination
      with the emission subtracted; frames here carry no emission buffer, and without this
      an emitter's noisy radiance bleeds onto its neighbours and the history feedback
      accumulates the bleeding frame after frame.
    reproject: consistency tests and history-length mode of the reprojection.
    """

    levels: int = 5
    feedback_level: Optional[int] = 0
    history_cap: float = 32.0
    spatial_frames: int = 4
    variance_boost: bool = True
    objectid: bool = True
    reproject: ReprojectConfig = ReprojectConfig()

    def __post_init__(self):
        if self.feedback_level is not None and not 0 <= self.feedback_level < max(self.levels, 1):
            raise ValueError(f"feedback_level {self.feedback_level} outside 0..{self.levels - 1}")


class SVGFState(NamedTuple):
    """illum: (H, W, 3) history of demodulated illumination; moments: (H, W, 2) first and
    second luminance moments; history_len: (H, W); geom: Geometry of the previous frame."""

    illum: jax.Array
    moments: jax.Array
    history_len: jax.Array
    geom: Geometry


def svgf_init(frame) -> SVGFState:
    """An empty history (length 0 everywhere) shaped like ``frame`` (a Frame)."""
    h, w = frame.color.shape[:2]
    dtype = jnp.asarray(frame.color).dtype
    return SVGFState(jnp.zeros((h, w, 3), dtype), jnp.zeros((h, w, 2), dtype),
                     jnp.zeros((h, w), dtype), geometry_of(frame))


def accumulate(state: SVGFState, illum: jax.Array, geom: Geometry, motion: jax.Array,
               alpha, alpha_moments, cfg: SVGFConfig):
    """Temporal accumulation, Schied et al. 2017 Sec. 4.1 (Eq. 1 and the moments' EMA).

    Args:
      state: previous SVGFState; illum: (H, W, 3) demodulated illumination of this frame;
      geom, motion: this frame's Geometry and (H, W, 2) motion vectors;
      alpha, alpha_moments: EMA weights (scalars or (H, W)).

    Returns:
      (illum_acc (H, W, 3), moments (H, W, 2), history_len (H, W), valid (H, W)).
    """
    rep = reproject({"illum": state.illum, "moments": state.moments}, state.history_len,
                    state.geom, geom, motion, cfg.reproject)
    h = jnp.where(rep.valid, jnp.minimum(rep.history_len + 1.0, cfg.history_cap), 1.0)
    a = jnp.where(rep.valid, jnp.maximum(alpha, 1.0 / h), 1.0)[..., None]
    am = jnp.where(rep.valid, jnp.maximum(alpha_moments, 1.0 / h), 1.0)[..., None]
    lum = illum @ _LUMA
    cur_moments = jnp.stack([lum, lum * lum], axis=-1)
    illum_acc = a * illum + (1 - a) * rep.values["illum"]
    moments = am * cur_moments + (1 - am) * rep.values["moments"]
    return illum_acc, moments, h, rep.valid


def temporal_variance(moments: jax.Array) -> jax.Array:
    """(H, W, 2) -> (H, W, 1): max(0, E[l^2] - E[l]^2) (Schied et al. 2017 Sec. 4.2)."""
    return jnp.maximum(moments[..., 1:2] - moments[..., 0:1] ** 2, 0.0)


def svgf_step(state: SVGFState, frame, params: dict, cfg: SVGFConfig = SVGFConfig()):
    """One SVGF frame.

    Args:
      state: previous SVGFState (``svgf_init(frame)`` for the first frame).
      frame: a Frame with color, albedo, motion and the guides (normal, depth; objectid used
        by the reprojection when present).
      params: dict of ``SVGF``'s parameters (alpha, alpha_moments, the filter's sigmas).
      cfg: static settings.

    Returns:
      (new_state, out) where out is a dict: color (H, W, 3) remodulated result, illum
      (H, W, 3) filtered illumination, variance (H, W, 1) estimate fed to the filter,
      history_len (H, W), valid (H, W) reprojection success.
    """
    geom = geometry_of(frame)
    illum = _demodulate(frame)
    illum_acc, moments, h, valid = accumulate(state, illum, geom, frame.motion,
                                              params["alpha"], params["alpha_moments"], cfg)
    var_t = temporal_variance(moments)
    if cfg.spatial_frames > 0:
        var_s = temporal_variance(_spatial_moments(moments, frame, params, cfg))
        if cfg.variance_boost:
            var_s = var_s * (cfg.spatial_frames / h)[..., None]
        var = jnp.where((h < cfg.spatial_frames)[..., None], var_s, var_t)
    else:
        var = var_t
    if cfg.levels > 0:
        filtered, feedback = _atrous(illum_acc, var, frame, params, cfg)
    else:
        filtered, feedback = illum_acc, illum_acc
    history = illum_acc if cfg.feedback_level is None else feedback
    new_state = SVGFState(history, moments, h, geom)
    out = {"color": _remodulate(filtered, frame), "illum": filtered, "variance": var,
           "history_len": h, "valid": valid}
    return new_state, out


class SVGF(Temporal):
    """SVGF as a temporal denoiser: ``step(state, frame) -> (state, Denoised(color, variance))``.

    Leaves: the EMA weights ``alpha`` and ``alpha_moments`` (Schied et al. 2017: 0.2) and the
    a-trous filter's ``sigma_l``, ``sigma_n``, ``sigma_z`` (scalars or (H, W) maps; the filter's
    also per level); ``config`` the static settings. The output variance is the one fed to the
    filter (temporal, or the 7x7 spatial estimate while the history is young)."""

    description = "SVGF: temporal accumulation and variance-guided a-trous (Schied et al. 2017)"
    alpha: jax.Array = eqx.field(default=0.2, converter=positive_leaf)
    alpha_moments: jax.Array = eqx.field(default=0.2, converter=positive_leaf)
    sigma_l: jax.Array = eqx.field(default=F.SVGF_DEFAULTS["sigma_l"], converter=positive_leaf)
    sigma_n: jax.Array = eqx.field(default=F.SVGF_DEFAULTS["sigma_n"], converter=positive_leaf)
    sigma_z: jax.Array = eqx.field(default=F.SVGF_DEFAULTS["sigma_z"], converter=positive_leaf)
    config: SVGFConfig = eqx.field(static=True, default=SVGFConfig())

    @property
    def needs(self) -> tuple[str, ...]:
        spatial = self.config.levels > 0 or self.config.spatial_frames > 0
        return ("albedo", "motion") + (("normal", "depth") if spatial else ())

    def init(self, frame) -> SVGFState:
        return svgf_init(frame)

    def step(self, state: SVGFState, frame):
        self.check(frame)
        state, out = svgf_step(state, frame, self.parameters(), self.config)
        return state, Denoised(out["color"], out["variance"])


# --- the boundary to jaxdenoise.filters and jaxdenoise.pipeline ------------------------------

_FACTORS = ("normal", "depth_svgf")  # Sec. 4.2: the 7x7 estimate is driven by depth and normals
_SPATIAL_RADIUS = 3                   # 7x7


def _demodulate(frame):
    return demodulate(frame.color, frame.albedo)[0]


def _remodulate(illum, frame):
    return remodulate(illum, frame.albedo)


def _guides(frame, cfg):
    frame.require("normal", "depth")
    g = {"normal": frame.normal, "depth": frame.depth}
    if cfg.objectid and frame.objectid is not None:
        g["objectid"] = frame.objectid
    return g


def _spatial_moments(moments, frame, params, cfg):
    """(H, W, 2) moments averaged over 7x7 with the filter's normal and depth weights."""
    p = {k: params[k] for k in ("sigma_n", "sigma_z")}
    p = {k: v[0] if jnp.ndim(v) in (1, 3) else v for k, v in p.items()}  # per-level: level 0
    guides = _guides(frame, cfg)
    return F.cross_filter(moments, guides, p, taps=F.dense_taps(_SPATIAL_RADIUS),
                          factors=_FACTORS + (("objectid",) if "objectid" in guides else ()))


def _atrous(illum, variance, frame, params, cfg):
    """(filtered illumination, the output of level ``cfg.feedback_level``)."""
    p = {k: params[k] for k in F.SVGF_DEFAULTS}
    levels = F.svgf_spatial(illum, variance, _guides(frame, cfg), p, levels=cfg.levels,
                            return_levels=True)
    fb = levels[cfg.feedback_level if cfg.feedback_level is not None else -1][0]
    return levels[-1][0], fb
