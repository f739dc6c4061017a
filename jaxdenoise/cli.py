"""The ``jaxdenoise`` command: ``demo``, ``denoise``, ``denoise-sequence`` and ``fit``.

Every user error (missing file, no colour, guides of another size, a method that needs a
buffer the file lacks, NaN/Inf, a params file for another filter, an existing output) ends in
one line ``jaxdenoise: error: ...`` on stderr and exit status 2; ``main`` returns the status.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from .cli_common import CliError, check_outputs

__all__ = ["main", "CliError", "build_parser", "check_outputs"]


def _user_errors() -> tuple:
    """The exceptions that mean "the input is wrong": printed as one line, exit status 2."""
    from .api import DenoiseError
    from .denoiser import ParameterError
    from .filters.factors import FilterError
    from .frame import FrameError
    from .io import ExrError
    from .readers import ReadError
    from .registry import MethodError
    from .store import StoreError
    from .tiles import TileError

    return (CliError, ReadError, ExrError, FrameError, MethodError, ParameterError, StoreError,
            FilterError, DenoiseError, TileError)


def _list_methods(args) -> int:
    from . import registry
    from .readers import read_frame

    frame = None
    if args.input:
        frame = read_frame(args.input, albedo=args.albedo, normal=args.normal,
                           layer=args.layer, sanitize=args.sanitize).frame
    ok, others = registry.available(frame)
    for name in ok + others:
        needs = ", ".join(registry.load(name).needs) or "color only"
        flag = "-" if name in others else ("*" if frame is not None and name == ok[0] else " ")
        print(f"{flag} {name:<24} needs {needs:<34} {registry.description(name)}")
    if frame is not None:
        print(f"(* the default for {args.input}; - needs a buffer it lacks)")
    return 0


def _denoise(args) -> int:
    from . import api, tiles
    from .io import write_exr, write_png
    from .readers import read_frame
    from .tonemap import to_png8

    if args.list_methods:
        return _list_methods(args)
    if not args.input or not args.output:
        raise CliError("denoise needs IN.exr and -o OUT.exr (or --list-methods)")
    inputs = (args.input, args.albedo, args.normal, args.params)
    check_outputs((args.output, args.preview), inputs, args.force)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a))
    loaded = read_frame(args.input, albedo=args.albedo, normal=args.normal, layer=args.layer,
                        sanitize=args.sanitize, max_pixels=args.max_pixels)
    if api.needs_samples(args.method):
        from .samples import with_samples

        loaded.frame = with_samples(loaded.frame, args.input)
    for line in loaded.describe():
        say(line)
    frame = loaded.frame
    name, denoiser = api.prepare(frame, args.method, args.params, source=str(args.input))
    frame, notes = api.complete(frame, denoiser, args.tile)
    for line in notes:
        say(f"note: {line}")
    say(f"method {name} ({'params from ' + args.params if args.params else 'default params'}"
        f"; needs {', '.join(denoiser.needs) or 'color only'}; given "
        f"{', '.join(frame.present())})")
    say(tiles.plan(denoiser, frame.shape, args.tile)[1])
    t0 = time.perf_counter()
    result = api.run(denoiser, frame, args.tile, quiet=args.quiet).color
    seconds = time.perf_counter() - t0
    channels, header, dropped = api.output_exr(loaded, result, name, denoiser,
                                                 args.input)
    if dropped:
        say(f"note: header attribute(s) {', '.join(dropped)} not carried (no writable type)")
    write_exr(args.output, channels, header)
    say(f"wrote {args.output} ({name}, {seconds:.2f} s including compilation)")
    if args.preview:
        write_png(args.preview, np.asarray(to_png8(result)))
        say(f"wrote {args.preview}")
    return 0


def _add_denoise(sub) -> None:
    p = sub.add_parser("denoise", help="denoise an EXR from the tracer, Blender Cycles, Mitsuba 3 "
                       "or any RGB EXR", description="Denoise IN.exr into OUT.exr. Buffers are "
                       "found by channel name (tracer, Cycles multilayer, Mitsuba AOVs, plain RGB); "
                       "channels not used are carried into the output untouched.")
    p.add_argument("input", nargs="?", metavar="IN.exr")
    p.add_argument("-o", "--output", metavar="OUT.exr", help="output EXR (never the input)")
    p.add_argument("--method", help="denoising method (default: the best one the input allows; "
                   "see --list-methods)")
    p.add_argument("--params", metavar="FILE", help="a denoiser file (.jdn) saved by "
                   "`jaxdenoise fit` or a training run")
    p.add_argument("--preview", metavar="OUT.png", help="also write a tone-mapped PNG")
    p.add_argument("--albedo", metavar="FILE",
                   help="albedo in a separate EXR or PFM (as oidnDenoise)")
    p.add_argument("--normal", metavar="FILE",
                   help="normals in a separate EXR or PFM (as oidnDenoise)")
    p.add_argument("--layer", help="view layer of a multilayer EXR (default: the first)")
    p.add_argument("--list-methods", action="store_true",
                   help="list the methods (with IN.exr: those that work on it)")
    p.add_argument("--sanitize", action="store_true", help="replace NaN/Inf input values with 0 "
                   "(default: they are an error)")
    p.add_argument("--max-pixels", type=int, default=16384 * 16384, metavar="N",
                   help="refuse inputs whose header declares more pixels (default 16384^2)")
    p.add_argument("--tile", type=int, metavar="N", help="denoise by N x N tiles with a halo "
                   "of the method's reach: the same image in the memory of a tile (default: "
                   "256-pixel tiles above 1024x1024 pixels; 0: never)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors")
    p.set_defaults(run=_denoise)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="jaxdenoise", description="Differentiable Monte Carlo "
                                     "denoising in JAX: try `jaxdenoise demo`.")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"jaxdenoise {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    from . import demo

    demo.add_parser(sub)
    _add_denoise(sub)
    from . import cli_fit

    cli_fit.register(sub)
    from . import cli_sequence

    cli_sequence.register(sub)
    return parser


def use_compilation_cache() -> None:
    """Keep XLA compilations on disk between runs (the filters compile for seconds, run in
    milliseconds). Uses $JAX_COMPILATION_CACHE_DIR when set, else ~/.cache/jaxdenoise/xla;
    JAXDENOISE_NO_CACHE=1 turns it off."""
    import jax

    if os.environ.get("JAXDENOISE_NO_CACHE") or jax.config.jax_compilation_cache_dir:
        return
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    jax.config.update("jax_compilation_cache_dir", str(base / "jaxdenoise" / "xla"))


def main(argv=None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 user error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command in ("demo", "denoise", "denoise-sequence"):
        from .memory import retain_freed_memory

        retain_freed_memory()  # before JAX starts its threads
        use_compilation_cache()
    run = getattr(args, "run", None) or getattr(args, "func", None)
    if run is None:
        parser.print_help()
        return 2
    try:
        return int(run(args) or 0)
    except _user_errors() as exc:
        print(f"jaxdenoise: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
