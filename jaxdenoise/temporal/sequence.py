"""A whole frame sequence as one ``jax.lax.scan`` of any temporal denoiser's ``step``.

``run_sequence(denoiser, frames)`` is a pure function of the denoiser (its leaves are the
parameters: alpha, the filter's sigmas, TAA's alpha and gamma) and the stacked frames, so it
jits once per structure and shape and is differentiable in every leaf: ``jax.grad`` of a loss
over all frames flows back through the recurrence, and ``fitting`` fits them on sequences.
``Chain`` runs several temporal denoisers one after the other within each frame (SVGF, then TAA
on its output).
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..denoiser import Denoised, ParameterError
from ..frame import Frame, FrameError, validate_frame
from ..xla import jit
from .base import Temporal

__all__ = ["Chain", "stack_frames", "run_sequence", "filter_sequence"]


class Chain(Temporal):
    """Temporal denoisers applied in turn within each frame: each sees the frame with the
    previous one's output as its colour (``Chain((SVGF(), TAA()))``). The output's variance
    is the last one a stage produced. Parameter names must differ between the stages."""

    stages: tuple

    def __check_init__(self):
        names = [n for s in self.stages for n in s.parameters()]
        clash = sorted({n for n in names if names.count(n) > 1})
        if clash:
            raise ParameterError(f"stages of a Chain share parameter name(s) {clash}")

    @property
    def needs(self) -> tuple[str, ...]:
        return tuple(sorted({b for s in self.stages for b in s.needs}))

    @property
    def description(self) -> str:
        return " + ".join(type(s).__name__ for s in self.stages)

    def parameters(self) -> dict:
        return {k: v for s in self.stages for k, v in s.parameters().items()}

    def replace_parameters(self, **values) -> "Chain":
        stages = tuple(s.replace_parameters(**{k: v for k, v in values.items()
                                               if k in s.parameters()}) for s in self.stages)
        return dataclasses.replace(self, stages=stages)

    def init(self, frame: Frame):
        return tuple(s.init(frame) for s in self.stages)

    def step(self, state, frame: Frame):
        states, variance = [], None
        for stage, st in zip(self.stages, state):
            st, out = stage.step(st, frame)
            states.append(st)
            frame = frame._replace(color=out.color)
            variance = variance if out.variance is None else out.variance
        return tuple(states), Denoised(frame.color, variance)


def stack_frames(frames: Sequence[Frame]) -> Frame:
    """A list of T Frames -> one Frame whose buffers are (T, H, W, C) jnp arrays (the jitter
    (T, 2)). A field must be present in all frames or in none (a FrameError names it)."""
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


def _first(frames: Frame) -> Frame:
    return jax.tree.map(lambda a: a[0], frames)


# jaxdenoise.xla.jit: its CPU options at top level; nested in fits, grad or vmap it is a plain jit
@partial(jit, static_argnames="return_states")
def run_sequence(denoiser: Temporal, frames: Frame, return_states: bool = False):
    """Filter a stacked sequence (``stack_frames``: buffers (T, H, W, C)).

    Returns the stacked ``Denoised`` ((T, H, W, 3) colour, (T, H, W, 1) variance or None),
    and with ``return_states`` also the state after every frame (stacked along T)."""
    frames.require(*denoiser.needs)

    def body(state, frame):
        state, out = denoiser.step(state, frame)
        return state, (out, state) if return_states else out

    _, outs = jax.lax.scan(body, denoiser.init(_first(frames)), frames)
    return outs


def filter_sequence(denoiser: Temporal, frames: Sequence[Frame], return_states: bool = False):
    """Validate a list of Frames (clear errors on NaN/Inf, bad shapes, bad jitter), stack and
    run ``denoiser``; numpy arrays out, as ``run_sequence``."""
    for t, f in enumerate(frames):
        try:
            validate_frame(f)
        except FrameError as e:
            raise FrameError(f"frame {t}: {e}") from None
    outs = run_sequence(denoiser, stack_frames(frames), return_states)
    return jax.tree.map(np.asarray, outs)
