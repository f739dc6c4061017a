"""Shared helpers of the studies: the results header, tables (Markdown + CSV), PNG plots, a
render cache and a timing helper.

- ``Report(name, out_dir, config)``: collects Markdown sections and writes ``NAME.md`` with a
  header naming the machine (CPU model, cores, load), the versions, the command and the sizes;
  ``Report.table(rows, columns, stem)`` renders a Markdown table and writes ``stem.csv``.
- ``render_cached(scene, spp=, size=, seed=)``: a tracer render cached as EXR under
  ``studies/cache/`` (git-ignored) together with its render time, so reference renders are paid
  for once; the file name carries ``tracer_key()``, a hash of the tracer's code.
- ``time_call(fn, *args)``: compile time apart, then the median of several runs after a warm-up;
  ``denoise_color()``: the one jitted call of a denoiser on a frame, the denoiser an argument.
- ``figure()`` / ``save_figure``: matplotlib (Agg) figures written as PNG.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import functools
import importlib.metadata
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
CACHE = Path(os.environ.get("JAXDENOISE_STUDIES_CACHE", ROOT / "cache"))

VERSIONS = ("jax", "jaxlib", "numpy", "jaxopt", "optimistix", "equinox", "embreex", "OpenEXR",
            "matplotlib", "pyoidn", "opencv-contrib-python-headless", "scikit-image")


# -- machine and versions ---------------------------------------------------------------------

def cpu_model() -> str:
    """The CPU model name from /proc/cpuinfo (platform.processor() elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def versions() -> dict[str, str]:
    """python and the installed versions of the packages in VERSIONS ('absent' if missing)."""
    out = {"python": platform.python_version()}
    for name in VERSIONS:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, text=True,
                              capture_output=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine_lines() -> list[str]:
    """Markdown bullet lines describing the machine, the versions and the moment."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    v = versions()
    return [
        f"- machine: {cpu_model()}, {os.cpu_count()} logical cores, {platform.system()} "
        f"{platform.release()}; load average at start {load[0]:.1f} (cores shared with "
        f"other work, so absolute times are noisy; ratios measured in the same run are not)",
        "- versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}, "
        f"commit {git_commit()}",
    ]


# -- the report -------------------------------------------------------------------------------

def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if v != v:
            return "nan"
        if v == 0 or 1e-3 <= abs(v) < 1e5:
            return f"{v:.4g}"
        return f"{v:.3e}"
    return str(v)


class Report:
    """One study's results: ``NAME.md`` (header + sections) and CSV tables in ``out_dir``."""

    def __init__(self, name: str, out_dir, config: dict, *, title: str, command: str | None = None):
        self.name, self.out = name, Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.config = dict(config)
        self.command = command or "python -m studies." + name + (
            " " + " ".join(sys.argv[1:]) if sys.argv[1:] and sys.argv[0].endswith(".py") else "")
        self.parts = [f"# {title}", "", f"Command: `{self.command}`", ""] + machine_lines()
        self.parts += ["- configuration: " + ", ".join(f"{k} = {_fmt(v)}"
                                                       for k, v in self.config.items()), ""]
        self.start = time.perf_counter()

    def text(self, *paragraphs: str) -> None:
        for p in paragraphs:
            self.parts += [p, ""]

    def table(self, rows: Sequence[dict], columns: Sequence[str] | None = None,
              stem: str | None = None) -> str:
        """Append a Markdown table of ``rows`` (dicts); write ``stem.csv`` (default NAME.csv).
        Returns the Markdown."""
        columns = list(columns or (rows[0].keys() if rows else []))
        md = write_table(rows, columns, self.out / f"{stem or self.name}.csv")
        self.parts += [md, ""]
        return md

    def image(self, path, caption: str) -> None:
        self.parts += [f"![{caption}]({Path(path).name})", ""]

    def write(self) -> Path:
        self.parts.append(f"_Study wall time: {time.perf_counter() - self.start:.0f} s._")
        path = self.out / f"{self.name}.md"
        path.write_text("\n".join(self.parts) + "\n")
        return path


def markdown_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_table(rows: Sequence[dict], columns: Sequence[str], csv_path) -> str:
    """Write ``rows`` to ``csv_path`` (full precision) and return them as a Markdown table."""
    with open(csv_path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in columns})
    return markdown_table(rows, columns)


# -- plots ------------------------------------------------------------------------------------

def figure(*args, **kwargs):
    """A matplotlib (fig, ax) on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(*args, **kwargs)


def save_figure(fig, path) -> Path:
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def pareto(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (time, error) not dominated by another (lower time and error),
    sorted by time."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], float("inf")
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


# -- renders ----------------------------------------------------------------------------------

CACHE_FORMAT = 2  # bump when what a cached file holds changes (2: keyed by tracer code)
TRACER = ROOT.parent / "tracer"


def _strip_docstrings(tree):
    import ast
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(
                    getattr(body[0], "value", None), ast.Constant) and isinstance(
                    body[0].value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return tree


def _imported_modules(source: Path) -> list[Path]:
    """The files of the package ``source`` reachable from its ``__init__.py`` by relative
    imports (``from .x import``, ``from . import x``), sorted: the code ``import tracer`` runs.
    Modules no render reaches (procedural scene generators, the Mitsuba reference) stay out."""
    import ast
    seen, todo = set(), [source / "__init__.py"]
    while todo:
        f = todo.pop()
        if f in seen or not f.exists():
            continue
        seen.add(f)
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                names = [node.module] if node.module else [a.name for a in node.names]
                todo += [source / f"{n.split('.')[0]}.py" for n in names]
    return sorted(seen)


@functools.lru_cache(maxsize=None)  # once per process: the key names the code it imported
def tracer_key(source: Path | None = None) -> str:
    """12 hex digits naming the tracer's code and the cache format, part of a cached render's
    file name.

    The hash is over the syntax trees, without docstrings, of the tracer modules a render runs
    (``_imported_modules``; comments and line numbers are not in a tree), so an edit of the
    documentation or of a module no render imports keeps the cache, while any change of the
    rendering code, even one that keeps the expectation but changes the noise, renews it."""
    import ast
    import hashlib
    source = Path(source or TRACER)
    h = hashlib.sha256(f"cache format {CACHE_FORMAT}".encode())
    for f in _imported_modules(source):
        h.update(str(f.relative_to(source)).encode())
        h.update(ast.dump(_strip_docstrings(ast.parse(f.read_text()))).encode())
    return h.hexdigest()[:12]


def _adopt_legacy(legacy: Path, keyed: Path, source: Path) -> bool:
    """Rename a render cached before the key existed (format 1, no key in its name) to its
    keyed name when it is newer than every file of the rendering code (``_imported_modules``),
    i.e. was written by the code as it is now; an older one is left alone (and rendered again
    under the key)."""
    if not legacy.exists():
        return False
    newest = max(f.stat().st_mtime for f in _imported_modules(Path(source)))
    if legacy.stat().st_mtime <= newest:
        return False
    os.replace(legacy, keyed)
    return True


def render_cached(scene: str, *, spp: int, size: tuple[int, int], seed: int = 0,
                  cache: Path | None = None, **opts):
    """(Frame, render seconds) of ``tracer.render``, cached as EXR under ``cache``.

    size is (height, width). The file name carries ``tracer_key()``, so a render made by other
    tracer code is never reused. The render time is stored as the header attribute
    ``render_seconds`` so that a cached render still reports what it cost."""
    from jaxdenoise.frame import frame_from_channels, frame_from_render
    from jaxdenoise.io import read_exr, write_exr

    cache = Path(cache or CACHE)
    h, w = size
    extra = "".join(f"_{k}-{v}" for k, v in sorted(opts.items()))
    stem = f"{scene}_{w}x{h}_{spp}spp_seed{seed}{extra}"
    key = tracer_key()
    path = cache / f"{stem}_t{key}.exr"
    if path.exists() or _adopt_legacy(cache / f"{stem}.exr", path, TRACER):
        channels, header = read_exr(path)
        return frame_from_channels(channels), float(header["render_seconds"])
    import tracer
    r = tracer.render(scene, spp=spp, seed=seed, width=w, height=h,
                      quiet=spp * w * h < 4_000_000, **opts)
    cache.mkdir(parents=True, exist_ok=True)
    header = {k: v for k, v in r.header.items() if isinstance(v, (str, int, float))}
    header["render_seconds"] = repr(float(r.stats["seconds"]))  # a str: EXR floats are 32-bit
    header["tracer_key"] = key
    tmp = path.with_suffix(f".tmp{os.getpid()}.exr")  # two studies may render the same frame
    write_exr(tmp, r.channels(), header)
    tmp.replace(path)
    return frame_from_render(r), float(r.stats["seconds"])


# -- timing -----------------------------------------------------------------------------------

def _block(x):
    import jax
    return jax.block_until_ready(x)


def time_call(fn: Callable, *args, repeats: int = 5, warmup: int = 1) -> dict:
    """Time ``fn(*args)`` (a jax.jit-ed function, or any callable).

    For a jitted function the compile time is measured apart (``lower(...).compile()``) and the
    compiled executable is timed; then ``warmup`` untimed calls and ``repeats`` timed ones
    (``warmup=0``, for an executable already run: the first call is one of the timed ones).
    Returns {compile_s, median_s, min_s, runs, result, compiled} (compiled: the executable,
    or ``fn`` itself when it is not jitted, to time again without recompiling)."""
    compile_s = 0.0
    call = fn
    if hasattr(fn, "lower"):
        t = time.perf_counter()
        call = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t
    runs = []
    t = time.perf_counter()
    try:
        result = _block(call(*args))
    except TypeError:
        # An executable whose function closes over arrays (a network's weights) can refuse
        # its own arguments when called ahead-of-time; the jit wrapper then times the same
        # computation (compiled once more, untimed).
        call = fn
        result = _block(call(*args))
        t = None
    if warmup == 0 and t is not None:  # already warm (an executable timed before): first counts
        runs.append(time.perf_counter() - t)
    for _ in range(warmup - 1):
        result = _block(call(*args))
    for _ in range(repeats - len(runs)):
        t = time.perf_counter()
        result = _block(call(*args))
        runs.append(time.perf_counter() - t)
    return {"compile_s": compile_s, "median_s": float(np.median(runs)), "min_s": float(min(runs)),
            "runs": runs, "result": result, "compiled": call}


@functools.lru_cache(maxsize=None)
def denoise_color() -> Callable:
    """``jaxdenoise.xla.jit(lambda d, f: d(f).color)``: the (H, W, 3) colour of denoiser ``d``
    on frame ``f``, the denoiser an argument, so one function serves every denoiser (compiled
    once per denoiser structure and frame shape) and ``time_call`` times it."""
    from jaxdenoise.xla import jit
    return jit(lambda d, f: d(f).color)


# -- command line -----------------------------------------------------------------------------

def parser(doc: str) -> argparse.ArgumentParser:
    """An argparse parser with the options every study shares: --out, --quick, --repeats."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=doc.split("\n\n", 1)[1] if "\n\n" in doc else None)
    p.add_argument("--out", type=Path, default=RESULTS, help="output folder (default %(default)s)")
    p.add_argument("--quick", action="store_true",
                   help="tiny sizes for a smoke test (seconds, not minutes); numbers meaningless")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement (median)")
    p.add_argument("--cache", type=Path, default=None,
                   help=f"render cache folder (default {CACHE})")
    return p
