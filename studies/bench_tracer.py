"""Tracer throughput against Mitsuba 3 (scalar_rgb) on ``cornell``, measured in the same run.

    python -m studies.bench_tracer [--quick] [--json FILE] [--repeats N]

Both render the same scene (ours reproduces ``mitsuba.cornell_box()``) at the same size, spp,
max depth and rr depth, with a box pixel filter, on the same number of parallel pipelines (2 by
default: Mitsuba's threads, the tracer's forked processes). After
one warm-up render each (scene build, BVH, first allocations), each renderer is timed
``--repeats`` times and the median is reported; samples/s = width * height * spp / seconds.
The Embree share is the tracer's time inside ``scene.run`` calls over its total pipeline time
(wall clock); CPU time counts every thread and child process; the integrator is also timed alone
on one thread in CPU time, which other jobs on a shared machine disturb less, with its Embree
calls' share of it. The tracer is timed on a pool of pipelines forked once (``tracer.Pipelines``,
like Mitsuba's thread pool) and with pipelines forked for each render.

Agreement: both renderers are also run to near convergence on a smaller image, and the relMSE
of ours against Mitsuba's is shown next to the relMSE of two Mitsuba renders with different
seeds (the noise floor at that spp). Writes studies/results/bench_tracer.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import types
from pathlib import Path

import numpy as np

import tracer
from tracer.atomic import atomic_write_text
from tracer.heap import keep_freed_memory
from tracer.mitsuba_ref import mitsuba_cornell
from tracer.render import BATCH_PATHS


def relmse(x: np.ndarray, ref: np.ndarray) -> float:
    """mean((x - ref)^2 / (ref^2 + 0.01)), the project's relMSE."""
    return float(np.mean((x - ref) ** 2 / (ref ** 2 + 0.01)))


def measure(size: int, spp: int, max_depth: int, repeats: int, threads: int) -> dict:
    """Median seconds of ours and Mitsuba's, interleaving the renderers so that load hits all.
    A render started right after ``mi.render`` returns runs slower, and its process CPU time
    counts Mitsuba's threads, which stay busy a moment: the bench waits 0.1 s after each
    Mitsuba render, and the two tracer modes take turns at coming first.

    Ours runs on a ``tracer.Pipelines`` pool (pipelines forked once, as Mitsuba's thread pool
    is made once) and, for comparison, with pipelines forked for every render (the default of
    ``tracer.render``). CPU time: the render's ``cpu_seconds`` (this process and its
    pipelines), Mitsuba's of mi.render alone."""
    from tracer.scenes import cornell

    kw = dict(width=size, height=size, spp=spp, max_depth=max_depth, rr_depth=5)
    sc = cornell()
    runs = {"pool": [], "fork": [], "mitsuba": []}
    with tracer.Pipelines(sc, threads) as pool:
        tracer.render(sc, pool=pool, seed=99, **kw)  # warm-up (forks the pool)
        tracer.render(sc, threads=threads, seed=99, **kw)
        mitsuba_cornell(threads=threads, seed=99, **kw)
        for r in range(repeats):  # pool and fork take turns at following Mitsuba
            for mode in ("mitsuba", "pool", "fork") if r % 2 == 0 else ("mitsuba", "fork", "pool"):
                if mode == "mitsuba":
                    timings = {}
                    seconds = mitsuba_cornell(threads=threads, seed=r, timings=timings, **kw)[1]
                    runs[mode].append((seconds, timings["cpu_seconds"], 0.0))  # mi.render alone
                    time.sleep(0.1)  # Mitsuba's threads stay busy a moment after mi.render
                    continue
                res = tracer.render(sc, seed=r, **({"pool": pool} if mode == "pool"
                                                   else {"threads": threads}), **kw)
                runs[mode].append((res.stats["seconds"], res.stats["cpu_seconds"],
                                   res.stats["embree_share"]))
    samples = size * size * spp
    med = {k: np.median(np.array(v), axis=0) for k, v in runs.items()}
    (t_ours, c_ours, share), (t_fork, c_fork, _), (t_theirs, c_theirs, _) = (
        med["pool"], med["fork"], med["mitsuba"])
    busy = lambda k: float(np.median([c / t for t, c, _ in runs[k]]))  # noqa: E731
    return {"tracer_samples_per_s": samples / t_ours, "mitsuba_samples_per_s": samples / t_theirs,
            "ratio": t_theirs / t_ours, "embree_time_share": float(share),
            "tracer_samples_per_cpu_s": samples / c_ours,
            "mitsuba_samples_per_cpu_s": samples / c_theirs, "cpu_ratio": c_theirs / c_ours,
            "tracer_cores_busy": busy("pool"), "mitsuba_cores_busy": busy("mitsuba"),
            "fork_per_render_samples_per_s": samples / t_fork,
            "fork_per_render_ratio": t_theirs / t_fork, "fork_per_render_cpu_ratio": c_theirs / c_fork,
            "tracer_seconds": [t for t, _, _ in runs["pool"]],
            "fork_per_render_seconds": [t for t, _, _ in runs["fork"]],
            "mitsuba_seconds": [t for t, _, _ in runs["mitsuba"]]}


class _TimedEmbree:
    """An Embree scene whose ``run`` calls add their thread CPU time to ``seconds``."""

    def __init__(self, emb):
        self.emb, self.seconds = emb, 0.0

    def run(self, *args, **kwargs):
        t0 = time.thread_time()
        out = self.emb.run(*args, **kwargs)
        self.seconds += time.thread_time() - t0
        return out


def _wrap_embree(sc, wrap) -> None:
    """Replace each Embree scene the integrator queries (the whole scene, ``Scene.occluders``
    and the one inside ``Scene.walls``) by ``wrap(emb)``, an object with the same ``run``."""
    for name, emb in (("_embree", sc.embree()), ("_occluders", sc.occluders())):
        object.__setattr__(sc, name, wrap(emb))
    if sc.walls() is not None:
        walls, inner = sc.walls()
        object.__setattr__(sc, "_walls", (walls, wrap(inner)))


def cpu_per_path(max_depth: int, paths: int = 1 << 19) -> dict:
    """Thread CPU ns per path of the integrator alone (one thread, render-sized batches that
    sweep a 256x256 cornell image row by row, so every region of it counts) and of its Embree
    calls: CPU time is what other jobs on a shared machine disturb least. Median of 5 runs of
    ``paths`` paths."""
    from tracer.integrator import trace
    from tracer.scenes import cornell

    keep_freed_memory()  # as the render pipelines do
    sc = cornell()  # a fresh scene: its Embree objects are wrapped, the cached ones are not
    timers = []
    _wrap_embree(sc, lambda emb: timers.append(_TimedEmbree(emb)) or timers[-1])
    npix = 256 * 256
    path, batches = np.arange(BATCH_PATHS), max(1, paths // BATCH_PATHS)
    kw = dict(seed=0, width=256, height=256, max_depth=max_depth, rr_depth=5)
    trace(sc, sc.camera(0), path, path, **kw)  # warm-up
    total, embree = [], []
    for _ in range(5):
        for timer in timers:
            timer.seconds = 0.0
        t0 = time.thread_time()
        for i in range(batches):
            k = path + i * BATCH_PATHS
            trace(sc, sc.camera(0), k % npix, k // npix, **kw)
        total.append((time.thread_time() - t0) / (batches * BATCH_PATHS) * 1e9)
        embree.append(sum(t.seconds for t in timers) / (batches * BATCH_PATHS) * 1e9)
    return {"trace_cpu_ns_per_path": float(np.median(total)),
            "embree_cpu_ns_per_path": float(np.median(embree)),
            "embree_cpu_share": float(np.median(np.divide(embree, total)))}


class _StageClock:
    """Exclusive thread CPU time of wrapped functions (a callee's time is not its caller's)."""

    def __init__(self):
        self.ns, self.stack = {}, []

    def wrap(self, label, f):
        def timed(*args, **kwargs):
            self.stack.append(0)
            t0 = time.thread_time_ns()
            try:
                return f(*args, **kwargs)
            finally:
                spent = time.thread_time_ns() - t0
                inner = self.stack.pop()
                self.ns[label] = self.ns.get(label, 0) + spent - inner
                if self.stack:
                    self.stack[-1] += spent
        return timed


_STAGES = {"tracer.integrator": ("trace", "path_keys", "primary_directions", "uniform2",
                                 "sample_light", "hit_emitters", "eval_bsdf", "sample_bsdf",
                                 "light_pdf", "power_heuristic", "_scatter_add", "_rows",
                                 "_skip_unless", "closest_hits"),
           "tracer.render": ("_buffers", "_centre_pass"), "tracer.workers": ("path_keys",)}


def stage_profile(size: int = 256, spp: int = 16, max_depth: int = 5) -> list[tuple[str, float]]:
    """Where a one-pipeline cornell render spends its CPU: (stage, thread CPU ns per sample)
    rows of the median (by total) of 3 renders after a warm-up. Each stage is a function of the tracer,
    timed exclusive of the stages it calls (``trace``: its own numpy lines); "embree" is
    every ``scene.run`` call; "render loop" is what no stage covers (batching, progress)."""
    import importlib

    from tracer.workers import Stats
    from tracer.scenes import cornell

    clock, saved = _StageClock(), []
    for name, funcs in _STAGES.items():
        mod = importlib.import_module(name)
        for f in funcs:
            if hasattr(mod, f):  # other versions of the tracer have other stages
                saved.append((mod, f, getattr(mod, f)))
                setattr(mod, f, clock.wrap(f, getattr(mod, f)))
    workers = importlib.import_module("tracer.workers")
    saved += [(workers, "trace", workers.trace), (Stats, "add", Stats.add)]
    workers.trace = importlib.import_module("tracer.integrator").trace  # the wrapped one
    Stats.add = clock.wrap("statistics (Welford merge, AOV sums)", Stats.add)
    sc = cornell()
    _wrap_embree(sc, lambda emb: types.SimpleNamespace(run=clock.wrap("embree", emb.run)))
    kw = dict(width=size, height=size, spp=spp, max_depth=max_depth, rr_depth=5, threads=1)
    try:
        tracer.render(sc, seed=99, **kw)
        runs = []
        for seed in range(3):
            clock.ns = {}
            t0 = time.thread_time_ns()
            tracer.render(sc, seed=seed, **kw)
            total = time.thread_time_ns() - t0
            runs.append(dict(clock.ns, **{"render loop": total - sum(clock.ns.values()),
                                          "whole render": total}))
    finally:
        for owner, f, orig in saved:
            setattr(owner, f, orig)
    mid = sorted(runs, key=lambda r: r["whole render"])[1]  # its rows add up to its whole
    return sorted(((k, v / (size * size * spp)) for k, v in mid.items()), key=lambda kv: -kv[1])


def agreement(size: int, spp: int, max_depth: int, threads: int) -> dict:
    kw = dict(width=size, height=size, spp=spp, max_depth=max_depth, rr_depth=5)
    ours = tracer.render("cornell", threads=threads, seed=1, **kw).buffers["color"]
    ref, _ = mitsuba_cornell(threads=threads, seed=2, **kw)
    ref2, _ = mitsuba_cornell(threads=threads, seed=3, **kw)
    return {"relmse_vs_mitsuba": relmse(ours, ref), "relmse_mitsuba_vs_mitsuba": relmse(ref2, ref),
            "mean_rgb_ours": ours.mean(axis=(0, 1)).tolist(),
            "mean_rgb_mitsuba": ref.mean(axis=(0, 1)).tolist()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="reduced sizes (under a minute)")
    p.add_argument("--json", help="write the figures as one flat JSON object to this file")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per renderer")
    p.add_argument("--threads", type=int, default=2, help="threads for both renderers")
    p.add_argument("--max-depth", type=int, default=5)
    args = p.parse_args(argv)
    size, spp, conv_size, conv_spp = (128, 8, 32, 1024) if args.quick else (256, 16, 64, 1024)
    repeats = args.repeats or (3 if args.quick else 5)
    t0 = time.perf_counter()
    load = os.getloadavg()[0]  # other jobs on the machine when the run started
    heap = keep_freed_memory()  # the tracer's pipelines set it; here both renderers run with it
    out = {"size": size, "spp": spp, "max_depth": args.max_depth, "threads": args.threads,
           "repeats": repeats}
    out |= measure(size, spp, args.max_depth, repeats, args.threads)
    out |= cpu_per_path(args.max_depth, 1 << (17 if args.quick else 19))
    profile = stage_profile(size, spp, args.max_depth)
    out |= {f"profile_ns_{k.split(' (')[0].replace(' ', '_')}": v for k, v in profile}
    out |= {"agreement_size": conv_size, "agreement_spp": conv_spp}
    out |= agreement(conv_size, conv_spp, args.max_depth, args.threads)
    out["wall_seconds"] = time.perf_counter() - t0
    out["load_average"] = load
    flat = {k: v for k, v in out.items() if not isinstance(v, list)}
    if args.json:
        atomic_write_text(args.json, json.dumps(flat, indent=1))
    lines = [
        "# Tracer throughput vs Mitsuba 3 (scalar_rgb), cornell",
        "",
        f"Command: `python -m studies.bench_tracer{' --quick' if args.quick else ''}`; "
        f"{platform.processor() or platform.machine()}, {args.threads} threads (Mitsuba) / pipelines (tracer), "
        f"{size}x{size}, {spp} spp, max_depth {args.max_depth}, rr_depth 5, box filter; "
        f"median of {repeats} runs after one warm-up.",
        "",
        "| renderer | samples/s | seconds per run |",
        "|---|---|---|",
        f"| tracer (numpy + embreex), pipelines forked once (``tracer.Pipelines``) | "
        f"{out['tracer_samples_per_s'] / 1e6:.3f} M | "
        + ", ".join(f"{s:.2f}" for s in out["tracer_seconds"]) + " |",
        f"| tracer, pipelines forked for every render (``render`` default) | "
        f"{out['fork_per_render_samples_per_s'] / 1e6:.3f} M | "
        + ", ".join(f"{s:.2f}" for s in out["fork_per_render_seconds"]) + " |",
        f"| Mitsuba 3 scalar_rgb | {out['mitsuba_samples_per_s'] / 1e6:.3f} M | "
        + ", ".join(f"{s:.2f}" for s in out["mitsuba_seconds"]) + " |",
        "",
        f"Ratio (tracer / Mitsuba throughput): **{out['ratio']:.2f}x** with the pool "
        f"({out['fork_per_render_ratio']:.2f}x forking per render); share of the tracer's "
        f"pipeline time inside Embree: {100 * out['embree_time_share']:.0f}%.",
        "",
        f"Per CPU second (CPU time of all threads and child processes, less sensitive to other "
        f"jobs on the machine): tracer {out['tracer_samples_per_cpu_s'] / 1e6:.3f} M, Mitsuba "
        f"{out['mitsuba_samples_per_cpu_s'] / 1e6:.3f} M samples, ratio {out['cpu_ratio']:.2f}x "
        f"({out['fork_per_render_cpu_ratio']:.2f}x forking per render). "
        f"Cores busy (CPU seconds per wall second): tracer {out['tracer_cores_busy']:.2f}, "
        f"Mitsuba {out['mitsuba_cores_busy']:.2f}.",
        "",
        f"Integrator alone, one thread, thread CPU time ({BATCH_PATHS // 1024}K-path batches sweeping "
        f"cornell 256x256): "
        f"{out['trace_cpu_ns_per_path']:.0f} ns per path, of which Embree "
        f"{out['embree_cpu_ns_per_path']:.0f} ns ({100 * out['embree_cpu_share']:.0f}%).",
        "",
        f"Where one pipeline's CPU goes (``stage_profile``: a 1-pipeline render of the same "
        f"image, thread CPU ns per sample, each function exclusive of those it calls):",
        "",
        "| stage | ns per sample | share |",
        "|---|---|---|",
        *(f"| {k} | {v:.0f} | {100 * v / profile[0][1]:.0f}% |" for k, v in profile),
        "",
        f"Agreement at {conv_size}x{conv_size}, {conv_spp} spp: relMSE(tracer, Mitsuba) = "
        f"{out['relmse_vs_mitsuba']:.2e}; relMSE(Mitsuba seed 3, Mitsuba seed 2) = "
        f"{out['relmse_mitsuba_vs_mitsuba']:.2e} (the noise floor). Mean RGB: tracer "
        f"{np.round(out['mean_rgb_ours'], 4).tolist()}, Mitsuba "
        f"{np.round(out['mean_rgb_mitsuba'], 4).tolist()}.",
        "",
        f"Both renderers run in one process with ``tracer.heap``'s malloc setting "
        f"({'set' if heap else 'not available here'}), which the tracer's pipelines make: freed "
        "memory is kept for reuse (a setting of the whole process, which Mitsuba's renders "
        "share).",
        "",
        f"Timings are wall clock on a machine shared with other jobs (1-minute load average "
        f"{load:.1f} at the start, {os.cpu_count()} cores); the ratio is the figure to read, since "
        "both renderers ran interleaved in the same process.",
    ]
    results = Path(__file__).parent / "results"
    results.mkdir(exist_ok=True)
    name = "bench_tracer_quick.md" if args.quick else "bench_tracer.md"
    atomic_write_text(results / name, "\n".join(lines) + "\n")
    print("\n".join(lines))
    return flat


if __name__ == "__main__":
    main()
