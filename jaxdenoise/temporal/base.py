"""The step interface every temporal denoiser shares.

A temporal denoiser is an ``equinox.Module`` (parameters as leaves, configuration static) with

    init(frame) -> state                        # an empty history shaped like ``frame``
    step(state, frame) -> (state, Denoised)     # one frame

so that one ``lax.scan`` (``sequence.filter_sequence``) runs any of them, alone or chained.
A frame's camera jitter, where it has one, travels in ``Frame.jitter``.
"""

from __future__ import annotations

import dataclasses

from ..denoiser import Denoised, Denoiser
from ..frame import Frame

__all__ = ["Temporal"]


class Temporal(Denoiser):
    """Base of the temporal denoisers (SVGF, TAA, ``Chain`` of them)."""

    needs = ("motion",)

    def init(self, frame: Frame):
        raise NotImplementedError

    def step(self, state, frame: Frame) -> tuple[object, Denoised]:
        raise NotImplementedError

    def __call__(self, frame: Frame) -> Denoised:
        """One frame without history (the first frame of a sequence)."""
        return self.step(self.init(frame), frame)[1]

    def replace_parameters(self, **values) -> "Temporal":
        return dataclasses.replace(self, **values)
