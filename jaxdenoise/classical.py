"""The classical filters as denoisers: each a configuration of ``jaxdenoise.filters`` applied to
the demodulated colour through ``pipeline.filter_frame`` (direct and indirect light apart when
the frame has them).

Every sigma is a leaf: a scalar, an (H, W) map, and for the a-trous filters also (L,) or
(L, H, W), one per level. Radius, levels and window are static configuration.

    JointBilateral()(frame).color                         # defaults
    JointBilateral(sigma_s=1.5, radius=3)(frame).color     # a scalar changed, a smaller window
    ATrous(levels=3, sigma_color=jnp.array([1.0, 0.5, 0.25]))(frame)
"""

from __future__ import annotations

from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp

from . import filters as F
from .denoiser import Denoised, Denoiser, positive_leaf
from .frame import Frame, FrameError
from .pipeline import filter_frame

__all__ = ["Filter", "Gaussian", "Bilateral", "JointBilateral", "ATrous", "SVGFSpatial", "NAMED"]


def _leaf(default):
    return eqx.field(default=default, converter=positive_leaf)


def _level_leaf():
    return eqx.field(default=None, converter=lambda v: None if v is None else positive_leaf(v))


def _guides(frame: Frame, names) -> dict:
    return {n: getattr(frame, n) for n in names if getattr(frame, n) is not None}


class Filter(Denoiser):
    """A classical filter: ``filter`` on the demodulated image, per light component.

    Subclasses set ``needs`` and ``need_variance`` and implement ``filter``."""

    need_variance = False

    def filter(self, image, variance, frame: Frame):
        """(H, W, 3) demodulated image, (H, W, 1) variance or None -> image or (image, var)."""
        raise NotImplementedError

    def __call__(self, frame: Frame) -> Denoised:
        self.check(frame)
        self.check_maps(frame)
        return filter_frame(frame, self.filter, need_variance=self.need_variance)


class Gaussian(Filter):
    """Gaussian blur (separable) of the demodulated colour."""

    description = "Gaussian blur (separable, radius 3) of the demodulated colour"
    sigma_s: jax.Array = _leaf(1.0)
    radius: int = eqx.field(static=True, default=3)

    @property
    def reach(self) -> int:
        # a horizontal pass, then a vertical one: r pixels along each axis
        return F.pass_reach(F.line_taps(self.radius, 1), ("spatial",))

    def filter(self, image, variance, frame):
        return F.gaussian(image, self.sigma_s, radius=self.radius)


class Bilateral(Filter):
    """Bilateral filter (Tomasi and Manduchi 1998) of the demodulated colour."""

    description = "bilateral filter (radius 3) of the demodulated colour"
    sigma_s: jax.Array = _leaf(1.5)
    sigma_color: jax.Array = _leaf(0.5)
    radius: int = eqx.field(static=True, default=3)
    window: str = eqx.field(static=True, default="square")

    @property
    def reach(self) -> int:
        return F.pass_reach(F.dense_taps(self.radius, window=self.window), ("spatial", "color"))

    def filter(self, image, variance, frame):
        return F.bilateral(image, self.sigma_s, self.sigma_color, radius=self.radius,
                           window=self.window)


class JointBilateral(Filter):
    """Joint bilateral filter: spatial x colour x normal x depth plane (Eisemann and Durand
    2004; Petschnigg et al. 2004) over a (2r+1)^2 square or a disc."""

    needs = ("albedo", "normal", "depth")
    description = "joint bilateral (radius 5): spatial x colour x normal x depth plane"
    sigma_s: jax.Array = _leaf(2.0)
    sigma_color: jax.Array = _leaf(0.5)
    sigma_n: jax.Array = _leaf(32.0)
    sigma_depth: jax.Array = _leaf(0.05)
    radius: int = eqx.field(static=True, default=5)
    window: str = eqx.field(static=True, default="square")
    factors = ("spatial", "color", "normal", "depth")

    @property
    def reach(self) -> int:
        return F.pass_reach(F.dense_taps(self.radius, window=self.window), self.factors)

    def filter(self, image, variance, frame):
        return F.joint_bilateral(image, _guides(frame, ("normal", "depth")), self.parameters(),
                                 radius=self.radius, window=self.window, factors=self.factors)


class _Levels(Filter):
    """Shared by the a-trous filters: parameters per level, (L,) or (L, H, W) besides the
    scalar and the (H, W) map."""

    levels: int = eqx.field(static=True, default=5)

    def shape_ok(self, name, shape):
        return len(shape) in (0, 2) or (len(shape) in (1, 3) and shape[0] == self.levels)

    def allowed_shapes(self, name):
        return f"a scalar, an (H, W) map, ({self.levels},) or ({self.levels}, H, W)"


class ATrous(_Levels):
    """Edge-avoiding a-trous wavelets (Dammertz et al. 2010): ``levels`` passes of the 5x5
    B3 stencil dilated by 2^i, edge-stopped by colour, normal and depth plane. Default
    sigma_color halves each level (``filters.atrous_schedule``); sigma_n 32 and sigma_depth
    0.05 at every level."""

    needs = ("albedo", "normal", "depth")
    description = "edge-avoiding a-trous wavelets, 5 levels (Dammertz et al. 2010)"
    sigma_color: Optional[jax.Array] = _level_leaf()
    sigma_n: Optional[jax.Array] = _level_leaf()
    sigma_depth: Optional[jax.Array] = _level_leaf()
    factors = ("color", "normal", "depth")

    @property
    def reach(self) -> int:
        return F.atrous_reach(self.levels, self.factors)

    def __post_init__(self):
        if self.sigma_color is None:
            self.sigma_color = F.atrous_schedule(1.0, self.levels)
        if self.sigma_n is None:
            self.sigma_n = jnp.full((self.levels,), 32.0)
        if self.sigma_depth is None:
            self.sigma_depth = jnp.full((self.levels,), 0.05)

    def filter(self, image, variance, frame):
        return F.atrous(image, _guides(frame, ("normal", "depth")), self.parameters(),
                        levels=self.levels, factors=self.factors)


class SVGFSpatial(_Levels):
    """SVGF's variance-guided a-trous filter (Schied et al. 2017, Sec. 4.4, eqs. 2-5): the
    luminance variance is filtered with squared weights and returned with the colour."""

    needs = ("albedo", "normal", "depth", "variance")
    description = "SVGF's variance-guided a-trous filter, 5 levels (Schied et al. 2017)"
    need_variance = True
    sigma_l: jax.Array = _leaf(F.SVGF_DEFAULTS["sigma_l"])
    sigma_n: jax.Array = _leaf(F.SVGF_DEFAULTS["sigma_n"])
    sigma_z: jax.Array = _leaf(F.SVGF_DEFAULTS["sigma_z"])

    @property
    def reach(self) -> int:
        return F.atrous_reach(self.levels, F.SVGF_FACTORS)

    def filter(self, image, variance, frame):
        if variance is None:
            raise FrameError("svgf_spatial needs a variance buffer for every filtered image")
        return F.svgf_spatial(image, variance, _guides(frame, ("normal", "depth")),
                              self.parameters(), levels=self.levels)


# The registry names of the classical filters (``jaxdenoise.registry`` lists every method).
NAMED = {"gaussian": Gaussian, "bilateral": Bilateral, "joint_bilateral": JointBilateral,
         "atrous": ATrous, "svgf_spatial": SVGFSpatial}
