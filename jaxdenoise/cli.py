"""The ``jaxdenoise`` command: ``demo``, ``denoise`` and ``fit``.

Every user error (missing file, no colour, guides of another size, a method that needs a
buffer the file lacks, NaN/Inf, a params file for another filter, an existing output) ends in
one line ``jaxdenoise: error: ...`` on stderr and exit status 2; ``main`` returns the status.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .frame import FrameError
from .io import ExrError
from .readers import ReadError

__all__ = ["main", "CliError", "available_methods", "choose_method", "load_method_params",
           "params_summary"]

# "Best available" order, most preferred first; methods missing from the registry are skipped.
# Held-out relMSE at 4 spp, 128x128, 1024 spp reference, on the built-in scenes (none of them
# in KPCN's or the MLP's training data; `python -m studies.kpcn_eval`, table in README.md):
#              KPCN   MLP    best classical   OIDN (albedo + normal)
#   cornell   .0044  .0049  .0054            .0068
#   whiteroom .0161  .0197  .0254            .0405
#   thin      .0191  .0211  .0223            .0135
# KPCN is best of ours on all three (and at 1 and 16 spp but for whiteroom 16 spp, where the
# best classical filter ties it), then the MLP; of the classical filters SVGF's spatial filter
# is best or close on the demo's scenes (`jaxdenoise demo --scene S`).
PREFERENCE = ("kpcn", "mlp", "svgf_spatial", "atrous", "joint_bilateral", "bilateral", "gaussian")


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


# Modules that add methods to the registry when imported (skipped when absent).
PROVIDERS = ("jaxdenoise.mlp", "jaxdenoise.kpcn")


def _registry():
    import importlib
    import importlib.util

    try:
        from . import methods
    except ImportError as exc:
        raise CliError(f"the method registry jaxdenoise.methods is unavailable ({exc})") from None
    for name in PROVIDERS:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name)
    return methods


def available_methods(frame=None) -> tuple[list, list]:
    """(methods whose needed buffers the frame has, the others), each in preference order."""
    methods = _registry().METHODS
    rank = {n: i for i, n in enumerate(PREFERENCE)}
    ordered = sorted(methods.values(), key=lambda m: (rank.get(m.name, len(rank)), m.name))
    have = set(frame.present()) if frame is not None else None
    ok = [m for m in ordered if have is None or set(m.needs) <= have]
    return ok, [m for m in ordered if m not in ok]


def choose_method(name: str | None, frame, source: str = "the input"):
    """The method called ``name`` (or the best available one), checked against the frame."""
    ok, _ = available_methods(frame)
    if name is None:
        if not ok:
            raise CliError(f"no registered method works with {source}")
        return ok[0]
    try:
        method = _registry().get_method(name)
    except (KeyError, ValueError) as exc:
        raise CliError(str(exc).strip("'\"")) from None
    missing = [b for b in method.needs if getattr(frame, b) is None]
    if missing:
        raise CliError(f"method {method.name!r} needs {', '.join(missing)}, which {source} lacks; "
                       f"methods that work without it: {', '.join(m.name for m in ok) or 'none'}")
    return method


def params_summary(params: dict) -> dict:
    """JSON-able summary: scalars and short vectors as numbers, per-pixel maps by their range."""
    out = {}
    for k, v in params.items():
        a = np.asarray(v)
        if a.size <= 16:
            out[k] = a.tolist()
        else:
            out[k] = f"map {'x'.join(map(str, a.shape))} in [{a.min():.4g}, {a.max():.4g}]"
    return out


def load_method_params(path, method_name: str | None):
    """(method name, params) from a ``jaxdenoise fit`` file, checked against ``--method``."""
    try:
        from .fit import load_params
    except ImportError as exc:
        raise CliError(f"--params needs jaxdenoise.fit, which is unavailable ({exc})") from None
    if not Path(path).is_file():
        raise CliError(f"params file {path}: no such file")
    try:
        name, params = load_params(path)
    except ValueError as exc:  # load_params names the file and the problem
        raise CliError(str(exc)) from None
    except Exception as exc:  # a foreign file can fail in npz/json parsing in other ways
        raise CliError(f"params file {path}: not a jaxdenoise params file ({exc})") from None
    if method_name is not None and name != method_name:
        raise CliError(f"params file {path} is for method {name!r}, not {method_name!r}")
    return name, params


def _check_params(method, params: dict, defaults: dict, shape, path) -> dict:
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise CliError(f"params file {path} has parameter(s) {', '.join(unknown)} that method "
                       f"{method.name!r} does not take (it takes {', '.join(sorted(defaults))})")
    for k, v in params.items():
        s = np.shape(v)
        if len(s) >= 2 and tuple(s[-2:]) != tuple(shape):
            raise CliError(f"params file {path}: map {k!r} is {s[-1]}x{s[-2]} but the image is "
                           f"{shape[1]}x{shape[0]}")
    return {**defaults, **params}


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


def _check_output(out: Path, inputs, force: bool) -> None:
    for src in inputs:
        if src is not None and Path(src).exists() and out.exists() and out.samefile(src):
            raise CliError(f"output {out} is the input {src}; "
                           "jaxdenoise never overwrites its input")
    if out.exists() and not force:
        raise CliError(f"output {out} exists; pass --force to overwrite it")
    if not out.parent.is_dir():
        raise CliError(f"output directory {out.parent} does not exist")


_JITTED: dict = {}


def jitted_apply(method):
    """``jax.jit(method.apply)``, one per method, so repeated calls reuse its compilations."""
    from jaxdenoise.xla import jit

    hit = _JITTED.get(method.name)
    if hit is None or hit[0] is not method:
        hit = _JITTED[method.name] = (method, jit(method.apply))
    return hit[1]


def to_jax_frame(frame):
    import jax.numpy as jnp

    return type(frame)(**{k: None if v is None else jnp.asarray(v)
                          for k, v in frame._asdict().items()})


def preview_u8(image) -> np.ndarray:
    """(H, W, 3) linear HDR -> uint8 display pixels through the project's tone map."""
    from .tonemap import to_png8

    return np.asarray(to_png8(np.asarray(image, np.float32)))


def _list_methods(args) -> int:
    from .readers import read_frame

    frame = None
    if args.input:
        frame = read_frame(args.input, albedo=args.albedo, normal=args.normal,
                           layer=args.layer, sanitize=args.sanitize).frame
    ok, others = available_methods(frame)
    for m in ok + others:
        flag = "-" if m in others else ("*" if frame is not None and m is ok[0] else " ")
        print(f"{flag} {m.name:<18} needs {', '.join(m.needs) or 'colour only':<24} "
              f"{m.description}")
    if frame is not None:
        print(f"(* the default for {args.input}; - needs a buffer it lacks)")
    return 0


def _denoise(args) -> int:
    import jax

    from .readers import read_frame

    if args.list_methods:
        return _list_methods(args)
    if not args.input or not args.output:
        raise CliError("denoise needs IN.exr and -o OUT.exr (or --list-methods)")
    out = Path(args.output)
    _check_output(out, (args.input, args.albedo, args.normal), args.force)
    if args.preview:
        _check_output(Path(args.preview), (args.input,), args.force)
    name, file_params = args.method, None
    if args.params:
        name, file_params = load_method_params(args.params, args.method)
    loaded = read_frame(args.input, albedo=args.albedo, normal=args.normal, layer=args.layer,
                        sanitize=args.sanitize)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a))
    for line in loaded.describe():
        say(line)
    frame = loaded.frame
    method = choose_method(name, frame, source=str(args.input))
    params = method.default_params()
    if file_params is not None:
        params = _check_params(method, file_params, params, frame.shape, args.params)
    say(f"method {method.name} ({'params from ' + args.params if args.params else 'default params'}"
        f"; needs {', '.join(method.needs) or 'colour only'}; given "
        f"{', '.join(frame.present())})")
    t0 = time.perf_counter()
    result = np.asarray(jax.block_until_ready(jitted_apply(method)(to_jax_frame(frame), params)))
    seconds = time.perf_counter() - t0
    if not np.isfinite(result).all():
        raise CliError(f"method {method.name!r} produced {int((~np.isfinite(result)).sum())} "
                       f"non-finite values on {args.input} (a bug: please report it)")
    channels = dict(loaded.channels)
    channels.update({c: result[..., i].astype(np.float32) for i, c in enumerate("RGB")})
    kept, dropped = carried_header(loaded.header)
    if dropped:
        say(f"note: header attribute(s) {', '.join(dropped)} not carried (no writable type)")
    header = {**kept, "jaxdenoise.method": method.name,
              "jaxdenoise.params": json.dumps(params_summary(params)),
              "jaxdenoise.input": os.path.basename(str(args.input))}
    from .io import write_exr, write_png

    write_exr(out, channels, header)
    say(f"wrote {out} ({method.name}, {seconds:.2f} s including compilation)")
    if args.preview:
        write_png(args.preview, preview_u8(result))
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
    p.add_argument("--params", metavar="FILE", help="parameters saved by `jaxdenoise fit`")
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
    try:
        from . import cli_fit
    except ImportError:
        cli_fit = None
    if cli_fit is not None:
        cli_fit.register(sub)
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
    if args.command in ("demo", "denoise"):
        use_compilation_cache()
    run = getattr(args, "run", None) or getattr(args, "func", None)
    if run is None:
        parser.print_help()
        return 2
    try:
        return int(run(args) or 0)
    except (CliError, ReadError, ExrError, FrameError) as exc:
        print(f"jaxdenoise: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
