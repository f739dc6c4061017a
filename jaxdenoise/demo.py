"""``jaxdenoise demo``: render a built-in scene noisy and converged, denoise it with every
available method, print a table of errors and times, write EXRs and one labelled PNG.

Times are wall-clock on this machine (``jaxdenoise.timing.time_call``): ``compile`` is the
first call minus a steady call (tracing plus XLA compilation), ``time`` the median of
``--repeats`` calls after it. The
reference render is cached under the output folder (``tracer.render_cached``: keyed by
scene, size, spp, seed, every render option and the tracer's code).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "run_demo", "Row"]


@dataclasses.dataclass
class Row:
    """One line of the demo table (errors against the reference; seconds)."""

    name: str
    relmse: float
    mse: float
    psnr: float
    ssim: float
    seconds: float | None = None
    compile_seconds: float | None = None
    error: str | None = None


def _metrics(x, ref) -> tuple[float, float, float, float]:
    import jax.numpy as jnp

    from . import metrics

    x, ref = jnp.asarray(x), jnp.asarray(ref)
    return tuple(float(f(x, ref)) for f in (metrics.relmse, metrics.mse, metrics.psnr,
                                            metrics.ssim))


def _oidn_runner(frame):
    """OIDN (Intel Open Image Denoise, the ``peers`` extra) as a comparison, or None."""
    try:
        import pyoidn
    except ImportError:
        return None
    color = np.maximum(np.asarray(frame.color, np.float32), 0)
    aux = {}
    if frame.albedo is not None and frame.normal is not None:
        aux = {"albedo": np.clip(np.asarray(frame.albedo, np.float32), 0, 1),
               "normal": np.asarray(frame.normal, np.float32)}
    return lambda: pyoidn.denoise(color, hdr=True, **aux)


def _preview(image) -> np.ndarray:
    from .tonemap import to_png8

    return np.asarray(to_png8(np.asarray(image, np.float32)))


def _render(scene, spp, seed, size, quiet):
    import tracer

    return tracer.render(scene, spp=spp, seed=seed, width=size[0], height=size[1], quiet=quiet)


def _reference(scene, spp, seed, size, out: Path, quiet):
    """(Frame, cache path, whether read from the cache) of the converged image: the one render
    cache (``tracer.render_cached``) in ``out/reference``."""
    from tracer.cache import cached_path, render_cached

    from .frame import frame_from_render

    opts = dict(spp=spp, seed=seed, width=size[0], height=size[1])
    cache = out / "reference"
    r = render_cached(scene, cache_dir=cache, quiet=quiet, **opts)
    return frame_from_render(r), cached_path(scene, cache, **opts), bool(r.stats.get("cached"))


def run_demo(*, scene="cornell", spp=4, ref_spp=1024, size=(64, 64), methods=None,
             params=None, out="out/demo", seed=0, repeats=3, quiet=False,
             stream=None) -> list[Row]:
    """Render, denoise with every method, write files; returns the table's rows.

    Args:
      scene: a name from ``tracer.scenes()``.
      spp, ref_spp: samples per pixel of the noisy image and of the reference.
      size: (width, height) in pixels.
      methods: method names to run (default: every method of ``jaxdenoise.registry`` the
        frame allows, plus ``oidn`` when pyoidn is installed).
      out: output folder (created).
      params: denoiser files (``jaxdenoise fit``, training runs), each run as a row
        ``fitted:METHOD``.
      repeats: timed calls after the first, per method.
    """
    import tracer

    from . import api, registry
    from .compose import compose
    from .cli_common import CliError
    from .frame import frame_from_render
    from .io import write_exr, write_png
    from .progress import Progress
    from .timing import time_call

    stream = stream or sys.stdout
    say = (lambda *a: None) if quiet else (lambda *a: print(*a, file=stream))
    if scene not in tracer.scenes():
        raise CliError(f"unknown scene {scene!r}; built-in scenes: {', '.join(tracer.scenes())}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    noisy = _render(scene, spp, seed, size, quiet)
    say(f"rendered {scene} {size[0]}x{size[1]} at {spp} spp in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    from tracer.cache import REFERENCE_SEED

    ref, ref_path, cached = _reference(scene, ref_spp, seed + REFERENCE_SEED, size, out, quiet)
    say(f"reference {ref_spp} spp: " + (f"read from {ref_path}" if cached else
                                         f"rendered in {time.perf_counter() - t0:.1f} s"))
    frame = frame_from_render(noisy)
    source = f"the {scene} render"
    if methods is None:
        runs = [registry.choose(frame, n, source) for n in registry.available(frame)[0]]
        oidn = _oidn_runner(frame)
    else:
        runs = [registry.choose(frame, m, source) for m in methods if m != "oidn"]
        oidn = _oidn_runner(frame) if "oidn" in methods else None
        if "oidn" in methods and oidn is None:
            raise CliError("method 'oidn' needs pyoidn: pip install -e '.[peers]'")
    for path in params or []:
        d = api.prepare(frame, None, path, source)[1]
        runs.append((f"fitted:{registry.name_of(d)}", d))
    write_exr(out / "noisy.exr", noisy.channels(), noisy.header)
    rows = [Row(f"noisy {spp}spp", *_metrics(frame.color, ref.color))]
    tiles = [([f"noisy {spp} spp", f"relMSE {rows[0].relmse:.4f}"], _preview(frame.color))]
    if oidn is not None:
        runs.append(("oidn", None))
    from .kernels import kernel_path

    say(f"filters' weighted sums on CPU: {kernel_path()} path")
    say(f"denoising with {', '.join(r[0] for r in runs)} (each first call compiles)")
    with Progress(len(runs), "denoising", quiet=quiet, delay=0.0) as bar:
        for name, d in runs:
            fn = oidn if d is None else (lambda d=d: api.run(d, frame).color)
            try:
                t = time_call(fn, repeats=repeats)
                image, comp, steady = np.asarray(t["result"]), t["compile_s"], t["median_s"]
                if not np.isfinite(image).all():
                    raise FloatingPointError(f"{int((~np.isfinite(image)).sum())} non-finite "
                                             "values in the result")
            except Exception as exc:  # one broken method must not hide the others' results
                msg = (str(exc).strip().splitlines() or [""])[0]
                rows.append(Row(name, *[float("nan")] * 4, error=f"{type(exc).__name__}: {msg}"))
                bar.update(1, failed=name)
                continue
            rows.append(Row(name, *_metrics(image, ref.color), steady,
                            comp if name != "oidn" else None))
            header = {**noisy.header, "jaxdenoise.method": name}
            rgb = {c: image[..., i] for i, c in enumerate("RGB")}
            write_exr(out / f"{name.replace(':', '_')}.exr", rgb, header)
            tiles.append(([*name.split(":"), f"relMSE {rows[-1].relmse:.4f}"], _preview(image)))
            bar.update(1, done=name)
    tiles.append((["reference", f"{ref_spp} spp"], _preview(ref.color)))
    rows_needed = -(-len(tiles) // 6)
    write_png(out / "compare.png", compose(tiles, columns=-(-len(tiles) // rows_needed)))
    say(format_table(rows))
    say(f"wrote {out}/noisy.exr, {out}/<method>.exr, {ref_path} and {out}/compare.png")
    return rows


def format_table(rows) -> str:
    """The demo table as aligned text (time and compile time in milliseconds)."""
    def ms(s):
        return "" if s is None else f"{1e3 * s:.1f}"

    w = max([18] + [len(r.name) for r in rows])
    lines = [f"{'method':<{w}} {'relMSE':>9} {'MSE':>10} {'PSNR dB':>8} {'SSIM':>6} "
             f"{'time ms':>9} {'compile ms':>11}"]
    for r in rows:
        if r.error:
            lines.append(f"{r.name:<{w}} FAILED {r.error}")
            continue
        lines.append(f"{r.name:<{w}} {r.relmse:>9.5f} {r.mse:>10.4g} {r.psnr:>8.2f} {r.ssim:>6.3f} "
                     f"{ms(r.seconds):>9} {ms(r.compile_seconds):>11}")
    return "\n".join(lines)


def _size(text: str) -> tuple[int, int]:
    import argparse

    w, _, h = text.lower().partition("x")
    try:
        size = (int(w), int(h or w))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be W or WxH, got {text!r}") from None
    if min(size) < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return size


def add_parser(sub) -> None:
    p = sub.add_parser("demo", help="render a built-in scene, denoise it with every method, "
                       "compare", description="Render a built-in scene noisy and converged, denoise "
                       "it with every available method, print relMSE, MSE, PSNR, SSIM and time "
                       "(compile time apart), and write the EXRs and one labelled PNG.")
    p.add_argument("--scene", default="cornell", help="built-in scene (default cornell; "
                   "see `tracer scenes`)")
    p.add_argument("--spp", type=int, default=4, help="samples per pixel of the noisy image (default 4)")
    p.add_argument("--ref-spp", type=int, default=1024, help="samples per pixel of the reference (default 1024)")
    p.add_argument("--size", type=_size, default=(64, 64), metavar="WxH",
                   help="image size (default 64x64)")
    p.add_argument("--methods", type=lambda s: [m.strip() for m in s.split(",") if m.strip()],
                   help="comma-separated method names (default: all available, oidn included "
                   "when pyoidn is installed)")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noisy render")
    p.add_argument("--params", action="append", metavar="FILE", help="parameters from "
                   "`jaxdenoise fit`, shown as fitted:METHOD (repeatable; default: the shipped "
                   "ones)")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed calls per method after the first (default 3)")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(run=_run)


def _run(a) -> int:
    rows = run_demo(scene=a.scene, spp=a.spp, ref_spp=a.ref_spp, size=a.size,
                    methods=a.methods, params=a.params, out=a.out, seed=a.seed,
                    repeats=a.repeats, quiet=a.quiet)
    failed = [r.name for r in rows if r.error]
    if failed:
        print(f"jaxdenoise: error: method(s) {', '.join(failed)} failed (see the table)",
              file=sys.stderr)
    return 1 if failed else 0
