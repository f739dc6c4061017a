"""Shared helpers of the studies: the results header, tables (Markdown + CSV), PNG plots, a
render cache and a timing helper.

- ``Report(name, out_dir, config)``: collects Markdown sections and writes ``NAME.md`` with a
  header naming the machine (CPU model, cores, load), the versions, the command and the sizes;
  ``Report.table(rows, columns, stem)`` renders a Markdown table and writes ``stem.csv``.
- ``render_cached(scene, spp=, size=, seed=)``: ``tracer.render_cached`` under
  ``studies/cache/`` (git-ignored), as (Frame, render seconds), so reference renders are paid
  for once.
- ``time_call(fn, *args)``: ``jaxdenoise.timing.time_call`` (compile time apart, then the
  median of several runs after a warm-up).
- ``denoise_color()``: the one jitted call of a denoiser on a frame, the denoiser an argument.
- ``figure()`` / ``save_figure``: matplotlib (Agg) figures written as PNG.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import functools
import importlib.metadata
import io
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from jaxdenoise.io import atomic_path, atomic_write_text
from jaxdenoise.timing import time_call  # noqa: F401  (the studies' timer is the library's)

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
CACHE = Path(os.environ.get("JAXDENOISE_STUDIES_CACHE", ROOT / "cache"))

VERSIONS = ("jax", "jaxlib", "numpy", "jaxopt", "optimistix", "equinox", "embreex", "OpenEXR",
            "matplotlib", "pyoidn", "opencv-contrib-python-headless", "scikit-image", "mitsuba",
            "bpy", "flip-evaluator")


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
        atomic_write_text(path, "\n".join(self.parts) + "\n")
        return path


def markdown_table(rows: Sequence[dict], columns: Sequence[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def write_table(rows: Sequence[dict], columns: Sequence[str], csv_path) -> str:
    """Write ``rows`` to ``csv_path`` (full precision) and return them as a Markdown table."""
    text = io.StringIO(newline="")
    w = csv.DictWriter(text, fieldnames=list(columns), extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({c: r.get(c, "") for c in columns})
    atomic_write_text(csv_path, text.getvalue())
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
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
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

def render_cached(scene: str, *, spp: int, size: tuple[int, int], seed: int = 0,
                  cache: Path | None = None, **opts):
    """(Frame, render seconds) of ``tracer.render_cached`` (the one render cache, keyed by
    every option and the tracer's code) under ``cache`` (default ``CACHE``); size is
    (height, width). A render read back reports the seconds of the render that made it."""
    import tracer
    from jaxdenoise.frame import frame_from_render

    h, w = size
    r = tracer.render_cached(scene, cache_dir=cache or CACHE, spp=spp, seed=seed, width=w,
                             height=h, quiet=spp * w * h < 4_000_000, **opts)
    return frame_from_render(r), float(r.stats["seconds"])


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
