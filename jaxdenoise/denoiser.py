"""The one denoiser interface: a pytree called on a Frame.

A ``Denoiser`` is an ``equinox.Module``: its array leaves are its parameters (scalars, per-level
vectors, per-pixel maps, network weights) and its static fields its configuration (radius,
levels, window, network shape). Calling it on a ``Frame`` returns a ``Denoised`` every time.
Because it is a pytree, a denoiser passes through ``jax.jit``, ``jax.grad`` and ``jax.vmap``
as it is, and fitting or training returns a denoiser of the same class with new leaves:

    d = JointBilateral(sigma_s=1.5)
    out = jaxdenoise.xla.jit(lambda d, f: d(f))(d, frame).color       # (H, W, 3)
    g = jax.grad(lambda d: jnp.mean(d(frame).color))(d).sigma_s       # d loss / d sigma_s

Temporal filters share one step signature instead: ``init(frame) -> state`` and
``step(state, frame) -> (state, Denoised)`` (``jaxdenoise.temporal``).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .frame import Frame

__all__ = ["Denoised", "Denoiser", "ParameterError", "positive_leaf"]


class ParameterError(ValueError):
    """A parameter of the wrong name, shape or value: the message names it."""


class Denoised(NamedTuple):
    """What every denoiser returns.

    Attributes:
      color: (H, W, 3) denoised colour, linear HDR.
      variance: (H, W, 1) the filtered luminance variance where the filter produces one
        (SVGF's spatial filter and temporal accumulation), else None.
    """

    color: jax.Array
    variance: Optional[jax.Array] = None


def positive_leaf(value) -> jax.Array:
    """A filter parameter as a floating array (the converter of the filters' fields): floats
    keep their precision (float64 under ``jax.enable_x64``), anything else becomes float32."""
    a = jnp.asarray(value)
    if not jnp.issubdtype(a.dtype, jnp.floating):
        return a.astype(jnp.float32)
    # a Python float gives a weakly typed array; a strong one matches the leaves of a loaded
    # file, so both share one compilation
    return a.astype(a.dtype) if isinstance(value, (int, float)) else a


class Denoiser(eqx.Module):
    """Base of every denoiser. Subclasses define their fields and ``__call__``.

    Class attributes:
      needs: Frame fields the denoiser reads besides ``color`` (a FrameError names the missing
        ones before anything is traced).
      description: one line for ``--list-methods`` and tables.
    """

    needs = ()
    description = ""

    def __call__(self, frame: Frame) -> Denoised:
        raise NotImplementedError

    @property
    def reach(self) -> Optional[int]:
        """How far (pixels, max(|dy|, |dx|)) an input pixel can be from an output pixel that it
        changes, derived from the static configuration: the halo a tile needs to be denoised as
        in the whole frame (``jaxdenoise.tiles``). None: not local (a frame-wide statistic, or
        unknown), so the denoiser is never tiled."""
        return None

    @property
    def align(self) -> int:
        """The period of a pixel grid, anchored at the frame's top-left corner, that the
        result depends on (a net's pooling): tiles start at multiples of it. 1: none."""
        return 1

    def conditioned(self, frame: Frame) -> Frame:
        """``frame`` as this denoiser conditions its input before filtering (KPCN's outlier
        clamp; the frame itself for most). The front door estimates a missing buffer from
        this frame (``api.complete``), so that the estimate sees what the filter sees."""
        return frame

    @property
    def conditioning_reach(self) -> int:
        """How far (pixels) ``conditioned`` reads around a pixel: 0 for a pixel-wise one."""
        return 0

    def check(self, frame: Frame) -> None:
        """Raise a FrameError naming every buffer of ``needs`` that ``frame`` lacks."""
        frame.require(*self.needs)

    def parameters(self) -> dict[str, jax.Array]:
        """The named parameter leaves (array fields), for fitting and files; networks, whose
        weights are not named parameters, return {}."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if not f.metadata.get("static", False) and eqx.is_array(getattr(self, f.name))}

    def with_parameters(self, **values) -> "Denoiser":
        """A copy with some named parameters replaced; each value is checked against the
        shapes this denoiser takes (``allowed_shapes``) and must be positive and finite."""
        known = self.parameters()
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ParameterError(f"{type(self).__name__} has no parameter(s) {', '.join(unknown)}; "
                                 f"it takes {', '.join(sorted(known)) or 'none'}")
        checked = {k: self.check_parameter(k, v) for k, v in values.items()}
        return self.replace_parameters(**checked)

    def replace_parameters(self, **values) -> "Denoiser":
        """A copy with named parameters replaced, unchecked (traced values welcome): the one
        place where a denoiser takes new parameter values (fitting goes through it)."""
        return dataclasses.replace(self, **values)

    def allowed_shapes(self, name: str) -> str:
        """A description of the shapes parameter ``name`` takes: a scalar, or an (H, W) map."""
        return "a scalar or an (H, W) map"

    def shape_ok(self, name: str, shape: tuple) -> bool:
        return len(shape) in (0, 2)

    def check_parameter(self, name: str, value) -> jax.Array:
        """``value`` as a float32 array, after checking its shape and sign (concrete values
        only; traced values pass through)."""
        if isinstance(value, jax.core.Tracer):
            return value
        a = np.asarray(value, np.float32)
        if not self.shape_ok(name, a.shape):
            raise ParameterError(f"parameter {name!r} of {type(self).__name__} must be "
                                 f"{self.allowed_shapes(name)}, got shape {a.shape}")
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ParameterError(f"parameter {name!r} of {type(self).__name__} must be positive "
                                 f"and finite")
        return jnp.asarray(a)

    def check_maps(self, frame: Frame) -> None:
        """Raise a ParameterError when a per-pixel map does not match the frame's size."""
        hw = tuple(frame.shape)
        for k, v in self.parameters().items():
            s = tuple(np.shape(v))
            if len(s) >= 2 and s[-2:] != hw:
                raise ParameterError(f"parameter map {k!r} is {s[-1]}x{s[-2]} but the image is "
                                     f"{hw[1]}x{hw[0]}")

