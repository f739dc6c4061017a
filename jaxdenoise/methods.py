"""The registry of denoising methods: name -> Method, used by the CLI, fitting and studies.

A Method is a pure function of (frame, params) with named positive parameters. The classical
methods here all go through ``jaxdenoise.pipeline.denoise`` (demodulate by albedo when present,
direct and indirect filtered separately when present, remodulate) and one configuration of
``jaxdenoise.filters``. Other modules (mlp, kpcn, fitted parameters) add theirs with
``register``.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from . import filters as F
from .frame import Frame, FrameError
from .pipeline import denoise


@dataclasses.dataclass(frozen=True)
class Method:
    """A named denoiser.

    Attributes:
      name: registry key.
      needs: Frame fields that must be present (e.g. ("albedo", "normal")).
      description: one line for tables and ``--help``.
      defaults: () -> dict name -> float or array, the default parameters.
      fn: (frame, params) -> (H, W, 3) denoised colour; pure, jittable, differentiable.
    """

    name: str
    needs: tuple[str, ...]
    description: str
    defaults: Callable[[], dict] = dataclasses.field(repr=False, compare=False)
    fn: Callable[[Frame, dict], jax.Array] = dataclasses.field(repr=False, compare=False)

    def default_params(self) -> dict[str, jax.Array]:
        """Named positive parameters (float32 arrays: scalars, or (L,) per a-trous level)."""
        return {k: jnp.asarray(v, jnp.float32) for k, v in self.defaults().items()}

    def apply(self, frame: Frame, params: dict | None = None) -> jax.Array:
        """Denoise ``frame`` with ``params`` (defaults when None); (H, W, 3) colour.

        Raises FrameError naming a missing buffer, ValueError naming unknown or missing
        parameters."""
        frame.require(*self.needs)
        if params is None:
            params = self.default_params()
        expected = set(self.defaults())
        if set(params) != expected:
            raise ValueError(f"method {self.name!r} takes parameters {sorted(expected)}, "
                             f"got {sorted(params)}")
        return self.fn(frame, dict(params))


METHODS: dict[str, Method] = {}


def register(method: Method, *, replace: bool = False) -> None:
    """Add a method to METHODS (a name already taken is an error unless ``replace``)."""
    if method.name in METHODS and not replace:
        raise ValueError(f"method {method.name!r} is already registered")
    METHODS[method.name] = method


def get_method(name: str) -> Method:
    """The registered method ``name``; an unknown name is a KeyError listing the known ones."""
    try:
        return METHODS[name]
    except KeyError:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(sorted(METHODS))}") from None


def _guides(frame: Frame, names):
    return {n: getattr(frame, n) for n in names if getattr(frame, n) is not None}


# Static radii of the dense methods (the sigmas are parameters; the support is fixed).
GAUSSIAN_RADIUS = 3
BILATERAL_RADIUS = 3
JBF_RADIUS = 5
LEVELS = 5


def _gaussian(frame, p):
    return denoise(frame, lambda x, v, f: F.gaussian(x, p["sigma_s"], radius=GAUSSIAN_RADIUS))


def _bilateral(frame, p):
    return denoise(frame, lambda x, v, f: F.bilateral(x, p["sigma_s"], p["sigma_color"],
                                                      radius=BILATERAL_RADIUS))


def _joint_bilateral(frame, p):
    return denoise(frame, lambda x, v, f: F.joint_bilateral(
        x, _guides(f, ("normal", "depth")), p, radius=JBF_RADIUS,
        factors=("spatial", "color", "normal", "depth")))


def _atrous(frame, p):
    return denoise(frame, lambda x, v, f: F.atrous(
        x, _guides(f, ("normal", "depth")), p, levels=LEVELS, factors=("color", "normal", "depth")))


def _svgf(frame, p):
    def filt(x, v, f):
        if v is None:
            raise FrameError("svgf_spatial needs a variance buffer for every filtered image")
        return F.svgf_spatial(x, v, _guides(f, ("normal", "depth")), p, levels=LEVELS)[0]
    return denoise(frame, filt, need_variance=True)


for _m in (
    Method("gaussian", (), "Gaussian blur (separable, radius 3) of the demodulated colour",
           lambda: {"sigma_s": 1.0}, _gaussian),
    Method("bilateral", (), "bilateral filter (radius 3) of the demodulated colour",
           lambda: {"sigma_s": 1.5, "sigma_color": 0.5}, _bilateral),
    Method("joint_bilateral", ("albedo", "normal", "depth"),
           "joint bilateral (radius 5): spatial x colour x normal x depth plane",
           lambda: {"sigma_s": 2.0, "sigma_color": 0.5, "sigma_n": 32.0, "sigma_depth": 0.05},
           _joint_bilateral),
    Method("atrous", ("albedo", "normal", "depth"),
           "edge-avoiding a-trous wavelets, 5 levels (Dammertz et al. 2010)",
           lambda: {"sigma_color": F.atrous_schedule(1.0, LEVELS),
                    "sigma_n": jnp.full((LEVELS,), 32.0), "sigma_depth": jnp.full((LEVELS,), 0.05)},
           _atrous),
    Method("svgf_spatial", ("albedo", "normal", "depth", "variance"),
           "SVGF's variance-guided a-trous filter, 5 levels (Schied et al. 2017)",
           lambda: dict(F.SVGF_DEFAULTS), _svgf),
):
    register(_m)
