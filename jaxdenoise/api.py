"""The Python front door: ``jaxdenoise.denoise`` and ``jaxdenoise.load``.

    import jaxdenoise
    out = jaxdenoise.denoise("render.exr")                    # the best method the file allows
    out = jaxdenoise.denoise(frame, method="atrous", params={"sigma_n": 64.0})
    d = jaxdenoise.load("fitted.jdn"); out = jaxdenoise.denoise(frame, d)

Reading, choosing and checking live here, so that Python users and the command line get the
same errors: a missing buffer, a parameter of the wrong name or shape, NaN or Inf in any
buffer, a parameter file made for another method.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import registry, tiles
from .denoiser import Denoised, Denoiser, ParameterError
from .frame import Frame, FrameError, validate_frame
from .xla import jit

__all__ = ["denoise", "load", "save", "prepare", "complete", "run", "describe", "output_exr",
           "needs_samples",
           "carried_header", "DenoiseError"]


class DenoiseError(ValueError):
    """A denoiser that produced non-finite values (a bug: the message says so)."""


load = registry.load
save = registry.save


def needs_samples(method) -> bool:
    """Whether ``method`` (None, a name, a file path or a Denoiser) reads ``Frame.samples``:
    a file is then read with its per-sample file (``samples.with_samples``)."""
    if method is None:
        return False
    d = method if isinstance(method, Denoiser) else registry.load(method)
    return "samples" in d.needs


def _as_frame(frame, method=None) -> tuple[Frame, str]:
    if isinstance(frame, (str, Path)):
        from .readers import read_frame

        loaded = read_frame(frame).frame
        if needs_samples(method):
            from .samples import with_samples

            loaded = with_samples(loaded, frame)
        return loaded, str(frame)
    if not isinstance(frame, Frame):
        raise FrameError(f"expected a Frame or the path of an EXR, got {type(frame).__name__}")
    return frame, "the frame"


def prepare(frame: Frame, method=None, params=None,
            source: str = "the frame") -> tuple[str, Denoiser]:
    """(name, denoiser) for ``frame``, every check done before anything is compiled.

    Args:
      frame: the Frame to denoise (its buffers decide the default method).
      method: None (the best method the buffers allow), a method name, a file path or a
        Denoiser.
      params: None; a dict of parameter values (scalars, per-level vectors, per-pixel maps)
        that replace the method's defaults; or the path of a denoiser file (``jaxdenoise fit``,
        training), which must match ``method`` when both are given.
    """
    if isinstance(params, (str, Path)):
        loaded = registry.load_file(params)[0]
        if method is not None:
            _, wanted = registry.choose(frame, method, source)
            if type(loaded) is not type(wanted):
                raise ParameterError(f"params file {params} holds a {registry.name_of(loaded)} "
                                     f"denoiser, not {registry.name_of(wanted)}")
        method, params = loaded, None
    name, denoiser = registry.choose(frame, method, source)
    if params:
        denoiser = denoiser.with_parameters(**params)
    denoiser.check_maps(frame)
    return name, denoiser


@jit
def _estimate(frame: Frame, denoiser: Denoiser):
    from .variance import estimate_variance

    return estimate_variance(denoiser.conditioned(frame))


def complete(frame: Frame, denoiser: Denoiser, tile=None) -> tuple[Frame, list[str]]:
    """``frame`` with the buffers ``denoiser`` needs and the frame lacks estimated from the
    image (``registry.ESTIMATED``: the variance, ``variance.estimate_variance``, of the frame as
    the denoiser conditions it, ``Denoiser.conditioned``), and one line per estimate, for the
    user to read. ``tile`` as in ``run``: a frame the denoiser runs on by tiles is estimated by
    tiles too."""
    from .variance import RADIUS

    notes = []
    if "variance" in denoiser.needs and frame.variance is None:
        plan = tiles.plan(denoiser, frame.shape, tile)[0]
        if plan is None:
            var = np.asarray(_estimate(frame, denoiser))
        else:
            halo = RADIUS + denoiser.conditioning_reach
            var = tiles.map_tiles(lambda f, _: _estimate(f, denoiser), frame, halo=halo,
                                  tile=plan.tile)
        frame = frame._replace(variance=var)
        notes.append("variance estimated from the image (the input has none): SVGF's spatial "
                     "estimate of the luminance moments over 3x3")
    return frame, notes


def run(denoiser: Denoiser, frame: Frame, tile=None, quiet: bool = True) -> Denoised:
    """``denoiser(frame)`` compiled (one compilation per denoiser structure and frame shape),
    as numpy arrays; a non-finite output is an error, never a silent NaN image.

    ``tile``: None tiles frames of more than ``tiles.AUTO_PIXELS`` pixels (``tiles.TILE``
    pixels a side, a halo of the denoiser's reach: the same result in bounded memory); 0 never
    tiles; N tiles with N-pixel tiles (``tiles.plan``). ``quiet=False`` shows a progress bar
    over the tiles of a slow frame."""
    import jax

    plan = tiles.plan(denoiser, frame.shape, tile)[0]
    if plan is None:
        jframe = jax.tree.map(jax.numpy.asarray, frame)
        out = jax.tree.map(np.asarray, tiles.compiled_call(denoiser, jframe))
    else:
        out = tiles.denoise_tiled(denoiser, frame, plan.tile, quiet=quiet)
    for field, value in out._asdict().items():
        if value is not None and not np.isfinite(value).all():
            raise DenoiseError(f"{type(denoiser).__name__} produced "
                               f"{int((~np.isfinite(value)).sum())} non-finite {field} values "
                               "(a bug: please report it)")
    return out


def denoise(frame, method=None, params=None, tile=None) -> Denoised:
    """Denoise ``frame`` (a Frame, or the path of an EXR of the tracer, Cycles or Mitsuba).

    ``method`` and ``params`` as in ``prepare``, ``tile`` as in ``run`` (large frames are
    denoised by tiles unless ``tile=0``). The frame is checked first (shapes, NaN or
    Inf in any buffer, negative variances: a FrameError names the buffer). Returns a
    ``Denoised`` of numpy arrays: ``color`` (H, W, 3) and, where the method filters one,
    ``variance`` (H, W, 1). A method that uses a variance runs on frames without one on an
    estimate (``complete``).
    """
    frame, source = _as_frame(frame, method)
    validate_frame(frame)
    _, denoiser = prepare(frame, method, params, source)
    return run(denoiser, complete(frame, denoiser, tile)[0], tile)


def describe(denoiser: Denoiser) -> dict:
    """JSON-able summary of a denoiser's named parameters: scalars and short vectors as
    numbers, per-pixel maps by their shape and range."""
    out = {}
    for k, v in denoiser.parameters().items():
        a = np.asarray(v)
        out[k] = a.tolist() if a.size <= 16 else (
            f"map {'x'.join(map(str, a.shape))} in [{a.min():.4g}, {a.max():.4g}]")
    return out



def carried_header(header: dict) -> tuple[dict, list[str]]:
    """The input header attributes an EXR writer can store again (strings, numbers, numeric
    vectors and matrices), and the names of those dropped (tile layouts, chromaticities...)."""
    keep, dropped = {}, []
    for k, v in header.items():
        ok = isinstance(v, (str, int, float, np.number)) or (
            isinstance(v, np.ndarray) and v.dtype.kind in "fiu" and v.ndim <= 2)
        if ok and k != "tiles":
            keep[k] = v
        else:
            dropped.append(k)
    return keep, dropped


def output_exr(loaded, color, name: str, denoiser: Denoiser,
               source) -> tuple[dict, dict, list[str]]:
    """(channels, header, dropped header names) of the output EXR of ``denoise``: the input's
    channels untouched but R, G, B, which hold ``color``; the input's header plus the method,
    its parameters and the input's file name (``source``)."""
    import json
    import os

    channels = dict(loaded.channels)
    channels.update({c: np.asarray(color[..., i], np.float32) for i, c in enumerate("RGB")})
    kept, dropped = carried_header(loaded.header)
    header = {**kept, "jaxdenoise.method": name,
              "jaxdenoise.params": json.dumps(describe(denoiser)),
              "jaxdenoise.input": os.path.basename(str(source))}
    return channels, header, dropped
