"""Fitting SVGF's and TAA's parameters on whole sequences with ``jaxdenoise.fit``.

``jaxdenoise.fit.fit`` fits a denoiser over a batch of independent frames. A sequence is not a
batch (the frames feed each other through the history), so the adapter ``Strips`` presents each
sequence of T frames (H, W, C) as *one* frame, its time strip (H, T * W, C): the frames side by
side, in order. ``Strips`` is itself a denoiser: it cuts the strip back into the stacked
(T, H, W, C) frames, runs the differentiable ``lax.scan`` of ``run_sequence`` and lays the
output out as a strip again, so the fit's loss (mean over pixels) is the mean per-frame loss
over the sequence and its gradient flows back through the recurrence. Several training
sequences of one size batch as several strips. Motion vectors stay per frame (they are read
after unpacking), so packing changes no value.

Only the ``global`` and ``per_level`` parameterisations apply: a map over the strip would be a
different map per frame, which ``run_sequence`` does not take.

    result = fit_sequence(SVGF(), noisy_frames, reference_frames, free=("alpha", "sigma_l"))
    result.denoiser  # the SVGF with its fitted alpha and sigma_l
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..denoiser import Denoised, Denoiser
from ..frame import Frame, FrameError, validate_frame
from .base import Temporal
from .sequence import run_sequence

__all__ = ["Strips", "pack", "unpack", "fit_sequence", "evaluate_sequence", "SEQUENCE_BOUNDS"]

# EMA weights are fractions: above 1 they would extrapolate; the filter's parameters keep the
# fitting code's default range.
SEQUENCE_BOUNDS = {"alpha": (1e-3, 1.0), "alpha_moments": (1e-3, 1.0),
                   "taa_alpha": (1e-3, 1.0), "taa_gamma": (1e-2, 1e2)}


def pack(frames: Sequence[Frame]) -> Frame:
    """T Frames of (H, W) -> one Frame, the time strip (H, T * W), frame t in columns
    [t W, (t + 1) W). Fields must be present in all frames or none."""
    fields = {}
    for name in Frame._fields:
        if name == "jitter":  # one pair per frame, kept apart (``Strips.jitter``)
            continue
        bufs = [getattr(f, name) for f in frames]
        if all(b is None for b in bufs):
            continue
        if any(b is None for b in bufs):
            raise FrameError(f"buffer {name!r} is missing in some frames of the sequence")
        fields[name] = np.concatenate([np.asarray(b) for b in bufs], axis=1)
    return Frame(**fields)


def unpack(strip, frames: int):
    """Inverse of ``pack`` for a Frame or one array: (..., H, T * W, C) -> (..., T, H, W, C)."""
    def cut(a):
        a = jnp.asarray(a)
        h, tw, c = a.shape[-3:]
        if tw % frames:
            raise FrameError(f"strip width {tw} is not a multiple of {frames} frames")
        a = a.reshape(a.shape[:-3] + (h, frames, tw // frames, c))
        return jnp.moveaxis(a, -3, -4)

    if isinstance(strip, Frame):
        return Frame(**{k: cut(v) for k, v in strip._asdict().items() if v is not None})
    return cut(strip)


def _pack_array(a):
    """(..., T, H, W, C) -> (..., H, T * W, C)."""
    a = jnp.moveaxis(a, -4, -3)
    return a.reshape(a.shape[:-4] + (a.shape[-4], a.shape[-3] * a.shape[-2], a.shape[-1]))


class Strips(Denoiser):
    """A temporal denoiser as a denoiser of time strips of ``frames`` frames (for ``fit``).

    ``jitter``: None, or per frame the camera jitter (x, y) in pixels, a tuple of pairs
    (static: the same for every sequence of the fit, as the tracer's Halton jitter is)."""

    inner: Temporal
    frames: int = eqx.field(static=True)
    jitter: Optional[tuple] = eqx.field(static=True, default=None)

    @property
    def needs(self):
        return self.inner.needs

    def parameters(self) -> dict:
        return self.inner.parameters()

    def replace_parameters(self, **values) -> "Strips":
        return dataclasses.replace(self, inner=self.inner.replace_parameters(**values))

    def check_maps(self, frame) -> None:
        return None

    def __call__(self, strip: Frame) -> Denoised:
        """(H, T * W, C) strip Frame -> (H, T * W, 3) strip of the filtered sequence."""
        frames = unpack(strip, self.frames)
        if self.jitter is not None:
            frames = frames._replace(jitter=jnp.asarray(self.jitter, jnp.float32))
        return Denoised(_pack_array(run_sequence(self.inner, frames).color))


def _strips(sequences, references):
    """Validate and pack (a sequence or a list of sequences, their references) -> strips, T."""
    if sequences and isinstance(sequences[0], Frame):
        sequences, references = [sequences], [references]
    if len(sequences) != len(references):
        raise ValueError(f"{len(sequences)} sequence(s) but {len(references)} reference "
                         "sequence(s)")
    lengths = {len(s) for s in sequences}
    if len(lengths) != 1 or min(lengths) < 1:
        raise ValueError(f"sequences must be non-empty and of one length, got lengths "
                         f"{sorted(lengths)}")
    strips, refs = [], []
    for s, (seq, ref) in enumerate(zip(sequences, references)):
        if len(ref) != len(seq):
            raise ValueError(f"sequence {s}: {len(seq)} frames but {len(ref)} references")
        for t, f in enumerate(seq):
            try:
                validate_frame(f)
            except FrameError as e:
                raise FrameError(f"sequence {s} frame {t}: {e}") from None
        strips.append(pack(seq))
        refs.append(np.concatenate([np.asarray(r.color if isinstance(r, Frame) else r, np.float32)
                                    for r in ref], axis=1))
    return strips, refs, lengths.pop()


def _jitter_of(sequences):
    """The (static) jitter of the training sequences: one tuple of (x, y) per frame, the same
    for every sequence, or None."""
    seqs = [sequences] if sequences and isinstance(sequences[0], Frame) else sequences
    jit = {None if all(f.jitter is None for f in s) else
           tuple(tuple(float(v) for v in np.asarray(f.jitter)) for f in s) for s in seqs}
    if len(jit) != 1:
        raise ValueError("the sequences of one fit must share their camera jitter")
    return jit.pop()


def fit_sequence(denoiser: Temporal, sequences, references, *, free=("alpha",),
                 bounds: dict | None = None, parameterisation: str = "global",
                 held_out=None, **fit_kwargs):
    """Fit a temporal denoiser's parameters to per-frame references with ``jaxdenoise.fit``.

    Args:
      denoiser: the temporal denoiser to fit (``SVGF()``, ``Chain((SVGF(), TAA()))``...), its
        leaves the start values.
      sequences: one sequence (a list of Frames) or a list of sequences of one length T; a
        frame's ``jitter``, if any, must be the same in every sequence.
      references: per sequence a list of T reference colours (arrays or Frames).
      free: the parameters to fit; the others stay fixed.
      bounds: name -> (lo, hi), over ``SEQUENCE_BOUNDS`` and the fitting code's defaults.
      parameterisation: "global" or "per_level".
      held_out: optional (sequences, references) of the same length T, scored after the fit.
      fit_kwargs: passed to ``jaxdenoise.fit.fit`` (solver, max_steps, loss, quiet, ...).

    Returns:
      the FitResult; its ``denoiser`` is the fitted temporal denoiser, its report the fit's
      (train and held-out losses are means over frames of the per-frame loss).
    """
    from ..fit import fit  # lazy: jaxdenoise.fit imports jaxopt and optimistix

    if parameterisation not in ("global", "per_level"):
        raise ValueError(f"sequences fit 'global' or 'per_level' parameters, not {parameterisation!r}"
                         " (a map over the time strip would be a different map per frame)")
    strips, refs, t = _strips(sequences, references)
    held = None
    if held_out is not None:
        h_strips, h_refs, th = _strips(*held_out)
        if th != t:
            raise ValueError(f"held-out sequences have {th} frames, the training ones {t}")
        held = (h_strips, h_refs)
    unknown = [n for n in free if n not in denoiser.parameters()]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; {type(denoiser).__name__} has "
                         f"{sorted(denoiser.parameters())}")
    strip = Strips(denoiser, t, _jitter_of(sequences))
    result = fit(strip, strips, refs, free=tuple(free),
                 bounds={**SEQUENCE_BOUNDS, **(bounds or {})}, parameterisation=parameterisation,
                 held_out=held, **fit_kwargs)
    return dataclasses.replace(result, denoiser=result.denoiser.inner)


def evaluate_sequence(denoiser: Temporal, sequences, references, *,
                      loss: str = "relmse") -> float:
    """Mean per-frame ``loss`` of ``denoiser`` over the sequences."""
    from ..fit import evaluate

    strips, refs, t = _strips(sequences, references)
    return evaluate(Strips(denoiser, t, _jitter_of(sequences)), None, strips, refs, loss=loss)
