"""``jaxdenoise denoise-sequence``: denoise the frames of an animation with a temporal method.

    jaxdenoise denoise-sequence frame_0000.exr frame_0001.exr ... -o out.exr

reads the frames in the order given (a shell glob of zero-padded numbers sorts them), runs one
temporal denoiser over the whole sequence (``jaxdenoise.temporal.filter_sequence``: SVGF + TAA
by default, or any of ``registry.SEQUENCE``, or a temporal model's file) and writes frame k to
``out_<k:04d>.exr`` (the tracer's ``--frames`` naming), each with the channels of its input
but R, G, B. Every frame must have the buffers the method needs (motion vectors for the
reprojecting methods) and the first frame's size; a jittered render's camera jitter comes
with its frame (``readers.read_frame``), so that TAA can undo it.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tracer.exr import sequence_path

from .cli_common import CliError, check_outputs

__all__ = ["register", "output_paths"]


def output_paths(output: str, frames: int) -> list[Path]:
    """``output`` with ``_0000``, ``_0001``... before its suffix, one per frame
    (``tracer.exr.sequence_path``)."""
    return [sequence_path(output, k) for k in range(frames)]


def _read(paths, args, needs):
    from .readers import read_frame

    loaded = []
    for path in paths:
        one = read_frame(path, layer=args.layer, sanitize=args.sanitize,
                         max_pixels=args.max_pixels)
        missing = [b for b in needs if b not in one.frame.present()]
        if missing:
            raise CliError(f"{path}: method {args.method!r} needs {', '.join(missing)}, which "
                           f"this file lacks (it has {', '.join(one.frame.present())})")
        if loaded and one.frame.shape != loaded[0].frame.shape:
            raise CliError(f"{path} is {one.frame.shape[0]}x{one.frame.shape[1]} but "
                           f"{paths[0]} is {loaded[0].frame.shape[0]}x"
                           f"{loaded[0].frame.shape[1]}: a sequence's frames share one size")
        loaded.append(one)
    return loaded


def run(args) -> int:
    from . import api, registry
    from .io import write_exr, write_png
    from .temporal import filter_sequence
    from .tonemap import to_png8

    outputs = output_paths(args.output, len(args.inputs))
    previews = [p.with_suffix(".png") for p in outputs] if args.preview else []
    check_outputs(outputs + previews, args.inputs, args.force)
    say = (lambda *a: None) if args.quiet else print
    denoiser = registry.load_sequence(args.method)
    loaded = _read([Path(p) for p in args.inputs], args, denoiser.needs)
    h, w = loaded[0].frame.shape
    say(f"method {args.method} ({denoiser.description}; needs {', '.join(denoiser.needs)}): "
        f"{len(loaded)} frames of {h}x{w}")
    t0 = time.perf_counter()
    result = filter_sequence(denoiser, [one.frame for one in loaded]).color
    seconds = time.perf_counter() - t0
    for k, (one, src, out) in enumerate(zip(loaded, args.inputs, outputs)):
        channels, header, _ = api.output_exr(one, result[k], args.method, denoiser, src)
        write_exr(out, channels, header)
        if previews:
            write_png(previews[k], np.asarray(to_png8(result[k])))
    also = f" and {len(previews)} previews" if previews else ""
    say(f"wrote {outputs[0]} .. {outputs[-1]}{also} ({seconds:.2f} s including compilation)")
    return 0


def register(subparsers) -> None:
    """Add the ``denoise-sequence`` subcommand to the CLI's subparsers."""
    from .registry import SEQUENCE

    p = subparsers.add_parser(
        "denoise-sequence", help="denoise the frames of an animation with a temporal method",
        description="Denoise the frames IN.exr... (in the order given) with one temporal "
        "method over the whole sequence, writing OUT_0000.exr, OUT_0001.exr, ...")
    p.add_argument("inputs", nargs="+", metavar="IN.exr", help="the frames, in order")
    p.add_argument("-o", "--output", required=True, metavar="OUT.exr",
                   help="output name; frame k goes to OUT_<k:04d>.exr")
    p.add_argument("--method", default=SEQUENCE[0], help=f"one of {', '.join(SEQUENCE)} or a "
                   f"temporal model's file (default {SEQUENCE[0]})")
    p.add_argument("--preview", action="store_true", help="also write OUT_<k:04d>.png")
    p.add_argument("--layer", help="view layer of multilayer EXRs (default: the first)")
    p.add_argument("--sanitize", action="store_true", help="replace NaN/Inf input values with 0 "
                   "(default: they are an error)")
    p.add_argument("--max-pixels", type=int, default=16384 * 16384, metavar="N",
                   help="refuse inputs whose header declares more pixels (default 16384^2)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(run=run)
