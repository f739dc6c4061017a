"""A whole frame sequence as one ``jax.lax.scan``: SVGF, then optionally TAA, frame by frame.

``run_sequence`` is a pure function of (stacked frames, params) with a static config, so it
jits once per shape and is differentiable in every parameter (alpha, alpha_moments, the
filter's parameters, TAA's alpha and gamma): ``jax.grad`` of a loss over all frames flows back
through the recurrence, and the fitting code can fit them on sequences.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..frame import Frame, FrameError, validate_frame
from ..xla import jit
from .reproject import geometry_of
from .svgf import SVGFConfig, svgf_default_params, svgf_init, svgf_step
from .taa import TAAConfig, taa_default_params, taa_init, taa_step

__all__ = ["SequenceConfig", "stack_frames", "default_params", "run_sequence",
           "filter_sequence"]


@dataclasses.dataclass(frozen=True)
class SequenceConfig:
    """svgf: SVGF settings, or None to pass the colour through; taa: TAA settings or None."""

    svgf: Optional[SVGFConfig] = SVGFConfig()
    taa: Optional[TAAConfig] = None


def stack_frames(frames: Sequence[Frame]) -> Frame:
    """A list of T Frames -> one Frame whose buffers are (T, H, W, C) jnp arrays.

    A field must be present in all frames or in none (a FrameError names it otherwise).
    """
    if not frames:
        raise FrameError("empty frame sequence")
    fields = {}
    for name in Frame._fields:
        bufs = [getattr(f, name) for f in frames]
        have = [b is not None for b in bufs]
        if any(have) and not all(have):
            raise FrameError(f"buffer {name!r} is present in only {sum(have)} of {len(bufs)} frames")
        if all(have):
            fields[name] = jnp.stack([jnp.asarray(b) for b in bufs])
    return Frame(**fields)


def default_params(cfg: SequenceConfig = SequenceConfig()) -> dict:
    """The parameters ``run_sequence`` reads for this config, at their defaults."""
    p = {}
    if cfg.svgf is not None:
        p.update(svgf_default_params())
    if cfg.taa is not None:
        p.update(taa_default_params())
    return p


def _first(frames: Frame) -> Frame:
    return jax.tree_util.tree_map(lambda a: a[0], frames)


# jaxdenoise.xla.jit: its CPU options at top level; nested in fits, grad or vmap it is a plain jit
@partial(jit, static_argnames="cfg")
def run_sequence(frames: Frame, params: dict, cfg: SequenceConfig = SequenceConfig(),
                 jitter: jax.Array | None = None) -> dict:
    """Filter a sequence.

    Args:
      frames: a stacked Frame (``stack_frames``), buffers (T, H, W, C); needs color and motion,
        and for SVGF albedo and the guides its filter uses.
      params: ``default_params(cfg)``-shaped dict (scalars or (H, W) maps).
      cfg: static config.
      jitter: None, or (T, 2) the camera's sub-pixel jitter (x, y) of each frame in pixels
        (the tracer's ``Render.jitter``, |jitter| < 1), which TAA undoes (``taa.unjitter``);
        the motion vectors must be those of the un-jittered cameras.

    Returns:
      dict of (T, ...) arrays: ``color`` (T, H, W, 3) the final output; with SVGF also
      ``svgf`` (its colour before TAA), ``variance``, ``history_len``, ``valid``.
    """
    frames.require("color", "motion")
    if cfg.svgf is not None:
        frames.require("albedo")
    f0 = _first(frames)
    carry0 = (svgf_init(f0) if cfg.svgf is not None else None,
              taa_init(f0.color, geometry_of(f0)) if cfg.taa is not None else None)

    def step(carry, xs):
        frame, jitter_t = xs
        s_svgf, s_taa = carry
        out = {}
        color = frame.color
        if cfg.svgf is not None:
            s_svgf, o = svgf_step(s_svgf, frame, params, cfg.svgf)
            color = o["color"]
            out.update(svgf=color, variance=o["variance"], history_len=o["history_len"],
                       valid=o["valid"])
        if cfg.taa is not None:
            s_taa, color = taa_step(s_taa, color, geometry_of(frame), frame.motion, params,
                                    cfg.taa, jitter_t)
        out["color"] = color
        return (s_svgf, s_taa), out

    _, outs = jax.lax.scan(step, carry0, (frames, jitter))
    return outs


def check_jitter(jitter, frames: int):
    """None, or the (frames, 2) float32 jitter array; a ValueError names a bad shape or value."""
    if jitter is None:
        return None
    j = np.asarray(jitter, np.float32)
    if j.shape != (frames, 2):
        raise ValueError(f"jitter must be ({frames}, 2) (x, y per frame), got shape {j.shape}")
    if not np.all(np.isfinite(j)) or np.abs(j).max() >= 1:
        raise ValueError(f"jitter must be finite and below 1 pixel in magnitude, got max "
                         f"{np.abs(j).max()}")
    return jnp.asarray(j)


def filter_sequence(frames: Sequence[Frame], params: dict | None = None,
                    cfg: SequenceConfig = SequenceConfig(), jitter=None) -> dict:
    """Validate a list of Frames (clear errors on NaN/Inf, bad shapes) and the optional
    (T, 2) jitter, stack and run.

    Returns ``run_sequence``'s dict as numpy arrays.
    """
    for t, f in enumerate(frames):
        try:
            validate_frame(f)
        except FrameError as e:
            raise FrameError(f"frame {t}: {e}") from None
    params = default_params(cfg) if params is None else params
    outs = run_sequence(stack_frames(frames), params, cfg, check_jitter(jitter, len(frames)))
    return {k: np.asarray(v) for k, v in outs.items()}
