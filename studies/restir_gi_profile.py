"""Where a ReSTIR GI frame's time goes, beside a path-traced frame of the same run.

``python -m studies.restir_gi_profile`` renders whiteroom (static camera, 1 spp) frame after
frame through ``tracer.render``, alternating path tracing (``gi="path"``) and ReSTIR GI
(``gi="restir"``, unbiased and biased), and times the passes of the ReSTIR GI frames by
wrapping the functions that make them (inclusive wall-clock time; nested passes are listed
indented under the pass that calls them). Writes studies/results/restir_gi_profile.md.

The traced paths (``gi_paths.trace_samples``, forked workers) and the render pipelines
(``Pipelines.run``) are timed as seen from the parent process.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

import tracer
from studies.restir_gi import reuse_settings
from tracer import gi_paths, pipelines, reservoir, restir_gi
from tracer.scenes import get_scene

OUT = Path(__file__).parent / "results"
render = importlib.import_module("tracer.render")  # the module (``tracer.render`` is the function)

# (label, module or class, attribute, depth in the listing); attributes missing from a
# version of the code are skipped
PASSES = [
    ("trace the paths (2 forked workers)", gi_paths, "trace_samples", 0),
    ("G-buffer of the first vertices", gi_paths, "gbuffer", 0),
    ("initial samples (L = indirect / w1)", gi_paths, "samples_of", 0),
    ("ReSTIR GI frame (all reuse)", restir_gi.ReSTIRGI, "frame", 0),
    ("initial reservoirs", restir_gi.ReSTIRGI, "initial", 1),
    ("temporal reuse", restir_gi.ReSTIRGI, "temporal", 1),
    ("spatial reuse", restir_gi.ReSTIRGI, "spatial", 1),
    # the code before the reuse passes were methods of their own: one ``_reuse`` for both,
    # told apart by its M clamp (only the temporal pass has one)
    ("temporal reuse", restir_gi.ReSTIRGI, "_reuse", 1),
    ("neighbour draws", restir_gi, "spatial_neighbours", 2),
    ("similarity tests", restir_gi.ReSTIRGI, "_similar", 2),
    ("target evaluation (gi_target)", restir_gi, "gi_target", 2),
    ("Jacobians", restir_gi, "reconnection_jacobian", 2),
    ("visibility rays (_sees)", restir_gi, "_sees", 2),
    ("reservoir updates (resample)", reservoir.Reservoirs, "resample", 2),
    ("outputs with the resampled light (with_first_vertex_light)", render,
     "with_first_vertex_light", 0),
    ("their statistics (stats_of_paths, this process)", render, "stats_of_paths", 0),
    ("render pipelines: the paths with their first bounces", pipelines.Pipelines, "run", 0),
    ("render pipelines: first hits, AOVs, the given light", pipelines.Pipelines, "run", 0),
]


class Timers:
    """Inclusive seconds per label, accumulated by wrappers around the PASSES' functions."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self.saved = []

    def install(self):
        for label, owner, name, _ in PASSES:
            fn = owner.__dict__.get(name) if isinstance(owner, type) else getattr(owner, name, None)
            if fn is None or any(o is owner and n == name for o, n, _ in self.saved):
                continue  # absent from this version of the code, or wrapped already
            self.saved.append((owner, name, fn))
            if name == "_reuse":
                label = lambda a, kw: ("spatial reuse" if kw.get("cap") is None  # noqa: E731
                                       else "temporal reuse")
            if name == "run":  # the pool's record pass (ReSTIR GI's paths) or the final one
                label = lambda a, kw: (  # noqa: E731
                    PASSES[-2 + (not getattr(a[2], "record", False))][0])
            if isinstance(fn, classmethod):
                setattr(owner, name, classmethod(self.wrap(label, fn.__func__)))
            else:
                setattr(owner, name, self.wrap(label, fn))
        return self

    def wrap(self, label, fn):
        """fn timed under ``label`` (a str, or label(args, kwargs) -> str)."""
        @functools.wraps(fn)
        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                key = label if isinstance(label, str) else label(a, kw)
                self.seconds[key] += time.perf_counter() - t0
        return timed

    def remove(self):
        for owner, name, fn in reversed(self.saved):
            setattr(owner, name, fn)
        self.saved = []


def profile(width: int, height: int, frames: int, scene_name: str = "whiteroom",
            reuse: dict | None = None) -> dict:
    """Per method: median s/frame of ``render`` (frames 1..) and per-pass s/frame (medians
    of frames 1..) for ReSTIR GI (``reuse``: GIConfig fields for both forms over their
    defaults); PT and GI frames interleaved."""
    scene = get_scene(scene_name)
    states = {name: restir_gi.new_restir_gi(width, height, 1, unbiased=u, **(reuse or {}))
              for name, u in (("unbiased", True), ("biased", False))}
    times = defaultdict(list)
    passes = {name: defaultdict(list) for name in states}
    timers = Timers().install()
    try:
        with tracer.Pipelines(scene, 2) as pool:
            for f in range(frames + 1):
                kw = dict(spp=1, seed=1 + f, width=width, height=height, max_depth=5,
                          frame=0, pool=pool)
                times["path tracing"].append(tracer.render(scene, **kw).stats["seconds"])
                for name, state in states.items():
                    timers.seconds.clear()
                    r = tracer.render(scene, gi="restir", restir_gi=state, **kw)
                    times[name].append(r.stats["seconds"])
                    for label, s in timers.seconds.items():
                        passes[name][label].append(s)
    finally:
        timers.remove()
    return {"frame": {k: float(np.median(v[1:])) for k, v in times.items()},
            "passes": {name: {k: float(np.median(v[1:])) for k, v in p.items()}
                       for name, p in passes.items()}}


def table(res: dict, width: int, height: int) -> list[str]:
    fr, ps = res["frame"], res["passes"]
    md = [f"\n## {width}x{height}\n",
          f"Frame time (median): path tracing {fr['path tracing']:.3f} s, ReSTIR GI unbiased "
          f"{fr['unbiased']:.3f} s ({fr['unbiased'] / fr['path tracing']:.2f}x), biased "
          f"{fr['biased']:.3f} s ({fr['biased'] / fr['path tracing']:.2f}x).\n",
          "| pass | unbiased s/frame | biased s/frame |", "|---|---|---|"]
    listed = set()
    for label, _, _, depth in PASSES:
        if label not in listed and (label in ps["unbiased"] or label in ps["biased"]):
            listed.add(label)
            cells = [f"{ps[m].get(label, 0.0):.4f}" for m in ("unbiased", "biased")]
            md.append(f"| {'&nbsp;&nbsp;' * 2 * depth}{label} | " + " | ".join(cells) + " |")
    return md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", default=["128x96", "256x192"])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--out", type=Path, default=OUT / "restir_gi_profile.md")
    p.add_argument("--title", default="ReSTIR GI: time per pass")
    p.add_argument("--reuse", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="GIConfig fields for both forms, e.g. k=1 radius=5 m_clamp=30")
    args = p.parse_args(argv)
    reuse = {}
    for item in args.reuse:
        name, value = item.split("=")
        reuse[name] = type(getattr(restir_gi.GIConfig, name))(value)
    cmd = (f"python -m studies.restir_gi_profile --sizes {' '.join(args.sizes)} "
           f"--frames {args.frames}" + (f" --reuse {' '.join(args.reuse)}" if args.reuse else ""))
    settings = (", ".join(f"{k} = {v:g}" for k, v in reuse.items()) + " for both forms"
                if reuse else reuse_settings())
    md = [f"# {args.title}\n",
          f"Command: `{cmd}`. whiteroom, static camera, 1 spp, max_depth 5, {args.frames} "
          f"frames after a warm-up frame, path tracing and ReSTIR GI frames interleaved "
          f"(one `tracer.Pipelines` pool of 2); ReSTIR GI: {settings}. "
          "Passes: inclusive wall-clock seconds per frame (medians), nested passes indented "
          "under their caller. 2-core machine shared with other jobs.\n"]
    for size in args.sizes:
        w, h = (int(v) for v in size.split("x"))
        md += table(profile(w, h, args.frames, reuse=reuse), w, h)
    args.out.write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
