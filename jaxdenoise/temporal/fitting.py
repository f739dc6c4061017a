"""Fitting SVGF's and TAA's parameters on whole sequences with ``jaxdenoise.fit``.

``jaxdenoise.fit.fit`` fits ``apply(frame, params)`` over a batch of independent frames. A
sequence is not a batch (the frames feed each other through the history), so the adapter
presents each sequence of T frames (H, W, C) as *one* frame, its time strip (H, T * W, C): the
frames side by side, in order. ``SequenceMethod.apply`` cuts the strip back into the stacked
(T, H, W, C) frames, runs the differentiable ``lax.scan`` of ``run_sequence`` and lays the
outputs out as a strip again, so the fit's loss (mean over pixels) is the mean per-frame loss
over the sequence and its gradient flows back through the recurrence. Several training
sequences of one size batch as several strips. Motion vectors stay per frame (they are read
after unpacking), so packing changes no value.

Only the ``global`` and ``per_level`` parameterisations apply: a map over the strip would be a
different map per frame, which ``run_sequence`` does not take.

    result = fit_sequence(noisy_frames, reference_frames, free=("alpha", "sigma_l"))
    result.params  # run_sequence's params, fitted
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from ..frame import Frame, FrameError, validate_frame
from .sequence import SequenceConfig, check_jitter, default_params, run_sequence

__all__ = ["SequenceMethod", "pack", "unpack", "fit_sequence", "evaluate_sequence",
           "SEQUENCE_BOUNDS"]

# EMA weights are fractions: above 1 they would extrapolate; the filter's parameters keep the
# fitting code's default range.
SEQUENCE_BOUNDS = {"alpha": (1e-3, 1.0), "alpha_moments": (1e-3, 1.0),
                   "taa_alpha": (1e-3, 1.0), "taa_gamma": (1e-2, 1e2)}


def pack(frames: Sequence[Frame]) -> Frame:
    """T Frames of (H, W) -> one Frame, the time strip (H, T * W), frame t in columns
    [t W, (t + 1) W). Fields must be present in all frames or none."""
    fields = {}
    for name in Frame._fields:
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


@dataclasses.dataclass(frozen=True)
class SequenceMethod:
    """``run_sequence`` as a fit method over time strips of ``frames`` frames (hashable, so the
    fitting code's compiled problems are reused). ``output``: the key of run_sequence's result
    that is scored ("color" the final output, "svgf" SVGF's output before TAA); ``jitter``:
    None or per frame the camera jitter (x, y) in pixels, a tuple of pairs (static: the same
    for every sequence of the fit, as the tracer's Halton jitter is)."""

    frames: int
    cfg: SequenceConfig = SequenceConfig()
    output: str = "color"
    jitter: tuple | None = None

    @property
    def name(self) -> str:
        parts = (["svgf"] if self.cfg.svgf is not None else []) + (
            ["taa"] if self.cfg.taa is not None else [])
        return "sequence:" + "+".join(parts or ["identity"])

    def default_params(self) -> dict:
        return default_params(self.cfg)

    def apply(self, strip: Frame, params: dict):
        """(H, T * W, C) strip Frame -> (H, T * W, 3) strip of the filtered sequence."""
        jitter = None if self.jitter is None else jnp.asarray(self.jitter, jnp.float32)
        out = run_sequence(unpack(strip, self.frames), params, self.cfg, jitter)
        return _pack_array(out[self.output])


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


def fit_sequence(sequences, references, *, cfg: SequenceConfig = SequenceConfig(),
                 free=("alpha",), params0: dict | None = None, bounds: dict | None = None,
                 parameterisation: str = "global", output: str = "color", jitter=None,
                 held_out=None, **fit_kwargs):
    """Fit ``run_sequence``'s parameters to per-frame references with ``jaxdenoise.fit.fit``.

    Args:
      sequences: a list of T Frames, or a list of such lists (same T and size).
      references: per frame a reference Frame or (H, W, 3) array, nested the same way.
      cfg: the static sequence config (SVGF and/or TAA).
      free: the parameters to fit (names of ``default_params(cfg)``); the others stay fixed.
      params0: start values (default ``default_params(cfg)``).
      bounds: name -> (lo, hi), over ``SEQUENCE_BOUNDS`` and the fitting code's defaults.
      parameterisation: "global" or "per_level".
      output: "color" or "svgf" (the scored output).
      jitter: None or (T, 2) camera jitter of the frames (the same for every sequence).
      held_out: optional (sequences, references) of the same length T, scored after the fit.
      fit_kwargs: passed to ``jaxdenoise.fit.fit`` (solver, max_steps, loss, quiet, ...).

    Returns:
      the FitResult; its params are a ``run_sequence`` params dict, its report the fit's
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
    method = SequenceMethod(t, cfg, output, _static_jitter(jitter, t))
    start = {**method.default_params(), **(params0 or {})}
    unknown = [n for n in free if n not in start]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; this config has {sorted(start)}")
    return fit(method, strips, refs, params0=start, free=tuple(free),
               bounds={**SEQUENCE_BOUNDS, **(bounds or {})}, parameterisation=parameterisation,
               held_out=held, **fit_kwargs)


def evaluate_sequence(sequences, references, params: dict, *,
                      cfg: SequenceConfig = SequenceConfig(), loss: str = "relmse",
                      output: str = "color", jitter=None) -> float:
    """Mean per-frame ``loss`` of ``run_sequence(params)`` over the sequences."""
    from ..fit import evaluate

    strips, refs, t = _strips(sequences, references)
    method = SequenceMethod(t, cfg, output, _static_jitter(jitter, t))
    return evaluate(method, params, strips, refs, loss=loss)


def _static_jitter(jitter, frames):
    j = check_jitter(jitter, frames)
    return None if j is None else tuple(map(tuple, np.asarray(j).tolist()))
