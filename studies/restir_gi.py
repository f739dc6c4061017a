"""ReSTIR GI study: the first bounce's indirect light resampled, against path tracing.

``python -m studies.restir_gi`` renders scenes lit mostly indirectly (``whiteroom``; ``bounce``,
lit only by panels hidden from the camera) at 1 and 2 samples per pixel over ``--frames``
frames, with a static camera (frame 0's camera, a new seed every frame) and the moving camera
of the scene's path, and writes studies/results/restir_gi.md and PNGs:

1. MSE and relMSE of the indirect light (the render's ``indirect`` buffer) against a path
   traced reference, at equal samples and at equal time (path tracing gets n = round(t / t_pt)
   samples per pixel, rendered), for path tracing and ReSTIR GI biased and unbiased.
2. Bias: the image mean of ``--bias-chains`` independent reservoir chains per pixel (each an
   independent run) against the reference's, with its standard error.
3. The same frames through denoisers: SVGF (temporal, ``jaxdenoise.temporal``) over the whole
   sequence and KPCN (``jaxdenoise.kpcn``, when its model ships) on the last frame; relMSE of
   the denoised colour against the reference colour.
4. Plots of the indirect light's MSE against frame and against time.

Times are wall-clock seconds of ``tracer.render`` per frame (2 pipelines; ReSTIR GI traces its
paths on 2 forked processes) on a 2-core machine shared with other jobs: ratios of runs made
one after the other only.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import tracer
from tracer import gi_paths as gp
from tracer import restir_gi as rg
from tracer.rng import frame_seed
from tracer.scenes import get_scene

OUT = Path(__file__).parent / "results"
SCENES = ("whiteroom", "bounce")
METHODS = {"ReSTIR GI unbiased": {"unbiased": True}, "ReSTIR GI biased": {"unbiased": False}}
EXPOSURE = 0.0


def reuse_settings() -> str:
    """The reuse settings ``new_restir_gi`` gives each form, in words."""
    parts = []
    for name, unbiased in (("unbiased", True), ("biased", False)):
        c = rg.new_restir_gi(1, 1, 1, unbiased=unbiased).config
        limit = "" if unbiased else f", reconnections with |J| > {c.max_jacobian:g} rejected"
        parts.append(f"{name}: temporal reuse (M clamp {c.m_clamp:g}), {c.iterations} spatial "
                     f"pass of k = {c.k} neighbours within {c.radius:g} px{limit}")
    return "; ".join(parts)


def relmse(x: np.ndarray, ref: np.ndarray) -> float:
    """mean((x - r)^2 / (r^2 + 0.01)) (the project's metric, ``jaxdenoise.metrics``)."""
    return float(np.mean((x - ref) ** 2 / (ref ** 2 + 0.01)))


class Study:
    def __init__(self, args):
        self.w, self.h, self.frames, self.ref_spp = args.width, args.height, args.frames, args.ref_spp
        self.depth = args.max_depth
        self.eval_moving = sorted({self.frames // 2 - 1, self.frames - 1})
        self._refs = {}

    def cam_frame(self, motion: str, f: int) -> int:
        return 0 if motion == "static" else f

    def reference(self, scene: str, frame: int):
        """(indirect, colour) of path tracing at ref_spp, float64 (H, W, 3)."""
        if (scene, frame) not in self._refs:
            r = tracer.render(scene, spp=self.ref_spp, seed=10 ** 6 + frame, width=self.w,
                              height=self.h, max_depth=self.depth, frame=frame)
            self._refs[scene, frame] = (r.buffers['indirect'].astype(np.float64),
                                        r.buffers['color'].astype(np.float64))
        return self._refs[scene, frame]

    def sequence(self, scene: str, motion: str, spp: int, gi_cfg=None, pool=None,
                 keep=False, evaluate=None):
        """Render the sequence: per evaluated frame (frame, MSE, relMSE of the indirect
        light), median s/frame (frames 1..), the Renders (keep=True) or the last one."""
        state = None if gi_cfg is None else rg.new_restir_gi(self.w, self.h, spp, **gi_cfg)
        gi = "path" if gi_cfg is None else "restir"
        errs, secs, renders = [], [], []
        for f in range(self.frames):
            cf = self.cam_frame(motion, f)
            r = tracer.render(scene, spp=spp, seed=1 + f, width=self.w, height=self.h,
                              max_depth=self.depth, frame=cf, gi=gi, restir_gi=state, pool=pool)
            secs.append(r.stats["seconds"])
            if evaluate is None or f in evaluate:
                ref = self.reference(scene, cf)[0]
                ind = r.buffers['indirect'].astype(np.float64)
                errs.append((f, float(np.mean((ind - ref) ** 2)), relmse(ind, ref)))
            if keep:
                renders.append(r)
        return errs, float(np.median(secs[1:])), renders if keep else [r]


def sampling_table(st: Study, scene: str, motion: str, pool) -> dict:
    """Rows per spp: path tracing at spp and at equal time, ReSTIR GI biased and unbiased."""
    evaluate = None if motion == "static" else st.eval_moving
    out = {}
    for spp in (1, 2):
        rows = {}
        pt_err, pt_t, _ = st.sequence(scene, motion, spp, None, pool, evaluate=evaluate)
        rows["path tracing"] = (pt_err, pt_t, spp)
        for name, cfg in METHODS.items():
            err, t, _ = st.sequence(scene, motion, spp, cfg, pool, evaluate=evaluate)
            pt2_err, pt2_t, _ = st.sequence(scene, motion, spp, None, pool, evaluate=evaluate)
            t_pt = 0.5 * (pt_t + pt2_t)  # the path tracer timed before and after
            n = max(spp, int(round(spp * t / t_pt)))
            eq_err, eq_t, _ = st.sequence(scene, motion, n, None, pool, evaluate=evaluate)
            rows[name] = (err, t, spp, t_pt, n, eq_err, eq_t)
        out[spp] = rows
    return out


def bias_rows(st: Study, scene: str, chains: int, frames: int) -> list:
    """Relative bias of the image mean of the indirect light after ``frames`` static frames:
    (method, mean / reference mean - 1, its standard error over the chains)."""
    ref = st.reference(scene, 0)[0].mean()
    rows = []
    for name, cfg in [("path tracing", None)] + list(METHODS.items()):
        state = None if cfg is None else rg.new_restir_gi(st.w, st.h, chains, **cfg)
        sc = get_scene(scene)
        for f in range(frames):
            o = gp.first_vertex_gi(sc, 0, spp=chains, seed=frame_seed(500 + f, 0),
                                   width=st.w, height=st.h, max_depth=st.depth, rr_depth=5,
                                   state=state)
        per_chain = o["indirect0"].mean(axis=(1, 2))
        rows.append((name, per_chain.mean() / ref - 1, per_chain.std() / np.sqrt(chains) / ref))
    return rows


def denoised_rows(st: Study, scene: str, motion: str, pool) -> list:
    """relMSE of the last frame's colour through SVGF (whole sequence) and KPCN, at 1 spp:
    path tracing, ReSTIR GI unbiased and biased, and path tracing at ReSTIR's time."""
    from jaxdenoise import api, registry
    from jaxdenoise.frame import frame_from_render
    from jaxdenoise.temporal import SVGF, filter_sequence

    kpcn = registry.load("kpcn") if registry.shipped_path("kpcn").is_file() else None
    last = st.frames - 1
    ref = st.reference(scene, st.cam_frame(motion, last))[1]
    runs = {"path tracing 1 spp": (None, 1)}
    runs.update({f"{k} 1 spp": (v, 1) for k, v in METHODS.items()})
    rows, times = [], {}
    for name, (cfg, spp) in runs.items():
        _, t, renders = st.sequence(scene, motion, spp, cfg, pool, keep=True, evaluate=[])
        times[name] = t
        frames = [frame_from_render(r) for r in renders]
        svgf = filter_sequence(SVGF(), frames).color[-1]
        row = [name, t, relmse(frames[-1].color, ref), relmse(svgf, ref)]
        row.append(relmse(api.run(kpcn, frames[-1]).color, ref) if kpcn else float("nan"))
        rows.append(row)
    n = max(1, int(round(times["ReSTIR GI unbiased 1 spp"] / times["path tracing 1 spp"])))
    _, t, renders = st.sequence(scene, motion, n, None, pool, keep=True, evaluate=[])
    frames = [frame_from_render(r) for r in renders]
    row = [f"path tracing {n} spp (equal time)", t, relmse(frames[-1].color, ref),
           relmse(filter_sequence(SVGF(), frames).color[-1], ref)]
    row.append(relmse(api.run(kpcn, frames[-1]).color, ref) if kpcn else float("nan"))
    rows.append(row)
    return rows


# the reuse settings scanned at equal time (``--scan``): fields of ``restir_gi.GIConfig``;
# "wide": one setting at a time from the paper's clamp of 30, "focus": around the best of
# "wide", "clamp": short histories and none, "neighbours", "radius" and "more": small radii
# at the clamp of 5, "jacobian": the biased form's limit on the reconnection Jacobian
_WIDE = [{"k": 1, "radius": 5.0}, {"k": 1, "radius": 5.0, "m_clamp": 10.0},
         {"k": 1, "radius": 5.0, "m_clamp": 100.0}, {"k": 1, "radius": 10.0},
         {"k": 1, "radius": 20.0}, {"k": 2, "radius": 10.0}, {"k": 3, "radius": 10.0},
         {"k": 5, "radius": 10.0}, {"k": 3, "radius": 20.0}, {"k": 3, "radius": 30.0},
         {"k": 3, "radius": 10.0, "iterations": 2}, {"k": 1, "radius": 10.0, "iterations": 2}]
SCAN = {"wide": [{"m_clamp": 30.0, "iterations": 1, **c} for c in _WIDE],
        "focus": [{"m_clamp": m, "k": 1, "radius": 5.0} for m in (5.0, 10.0, 20.0, 30.0)]
        + [{"m_clamp": 10.0, "k": k, "radius": r} for k, r in ((1, 10.0), (2, 5.0), (2, 10.0),
                                                              (3, 10.0))],
        "clamp": [{"m_clamp": m, "k": 1, "radius": 5.0} for m in (1.0, 2.0, 3.0, 5.0)]
        + [{"temporal": False, "k": 1, "radius": 5.0}],
        "neighbours": [{"m_clamp": 5.0, "k": k, "radius": r}
                       for k, r in ((1, 3.0), (1, 5.0), (2, 3.0), (2, 5.0), (3, 5.0))],
        "radius": [{"m_clamp": 5.0, "k": k, "radius": r}
                   for k, r in ((1, 1.5), (1, 2.0), (1, 3.0), (2, 2.0), (3, 2.0), (3, 3.0))],
        "more": [{"m_clamp": m, "k": k, "radius": r, "iterations": n}
                 for m, k, r, n in ((5.0, 3, 2.0, 1), (5.0, 5, 2.0, 1), (5.0, 3, 1.5, 1),
                                    (5.0, 5, 3.0, 1), (5.0, 3, 2.0, 2), (10.0, 3, 2.0, 1))],
        "jacobian": [{"m_clamp": 5.0, "k": k, "radius": 2.0, "max_jacobian": j}
                     for k in (1, 3) for j in (10.0, 3.0, 2.0)]}


def scan_name(cfg: dict) -> str:
    c = rg.GIConfig(**cfg)
    history = f"M={c.m_clamp:g}" if c.temporal else "no temporal"
    limit = "" if c.unbiased or "max_jacobian" not in cfg else f" J<={c.max_jacobian:g}"
    return (f"{history} k={c.k} r={c.radius:g} n={c.iterations}{limit} "
            f"{'unbiased' if c.unbiased else 'biased'}")


def scan_run(st: Study, scene: str, motion: str, spp: int, cfg: dict, pool, rep: int) -> dict:
    """One configuration's sequence (seeds of repetition ``rep``), each frame rendered right
    after path tracing's at the same spp (interleaved): median s/frame of both (frames 1..)
    and MSE of both at the last frame."""
    state = rg.new_restir_gi(st.w, st.h, spp, **cfg)
    t_gi, t_pt = [], []
    for f in range(st.frames):
        cf = st.cam_frame(motion, f)
        kw = dict(spp=spp, seed=1 + f + 1000 * rep, width=st.w, height=st.h,
                  max_depth=st.depth, frame=cf, pool=pool)
        pt = tracer.render(scene, **kw)
        gi = tracer.render(scene, gi="restir", restir_gi=state, **kw)
        t_pt.append(pt.stats["seconds"])
        t_gi.append(gi.stats["seconds"])
    ref = st.reference(scene, st.cam_frame(motion, st.frames - 1))[0]
    def mse(r):
        return float(np.mean((r.buffers["indirect"].astype(np.float64) - ref) ** 2))
    return {"t": float(np.median(t_gi[1:])), "t_pt": float(np.median(t_pt[1:])),
            "mse": mse(gi), "mse_pt": mse(pt)}


def scan(st: Study, scene: str, spps, configs, pool, reps: int = 1) -> list[str]:
    """Equal-time table of the configurations: efficiency ratio MSE_pt t_pt / (MSE t), with
    path tracing's MSE pooled over all its interleaved runs (one per configuration and
    repetition); a configuration's MSE and times are means over ``reps`` repetitions."""
    md = []
    for motion in ("static", "moving"):
        for spp in spps:
            runs = []
            for cfg in configs:
                rs = [scan_run(st, scene, motion, spp, cfg, pool, rep) for rep in range(reps)]
                runs.append((cfg, {k: float(np.mean([r[k] for r in rs])) for k in rs[0]}))
            mse_pt = float(np.mean([r["mse_pt"] for _, r in runs]))
            md += [f"\n### {scene}, {motion} camera, {spp} spp\n",
                   f"Path tracing's MSE at {spp} spp (last frame, mean of {len(runs) * reps} "
                   "runs): "
                   f"{mse_pt:.5f}.\n",
                   "| configuration | s/frame | PT s/frame | MSE | equal samples | "
                   "equal time (efficiency) |", "|---|---|---|---|---|---|"]
            for cfg, r in runs:
                md.append(f"| {scan_name(cfg)} | {r['t']:.3f} | {r['t_pt']:.3f} | "
                          f"{r['mse']:.5f} | {mse_pt / r['mse']:.1f}x | "
                          f"{mse_pt * r['t_pt'] / (r['mse'] * r['t']):.2f}x |")
            print("\n".join(md[-len(runs) - 5:]), flush=True)
    return md


def plot(tables: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(tables)
    fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 7.0), squeeze=False)
    for c, (scene, motion) in enumerate(keys):
        rows = tables[scene, motion][1]
        ax, ax2 = axes[0, c], axes[1, c]
        for name, row in rows.items():
            err = row[0]
            ax.semilogy([e[0] for e in err], [e[1] for e in err], "o-", ms=3, label=name)
            t = row[1]
            ax2.loglog([t], [err[-1][1]], "o", label=f"{name} 1 spp")
            if len(row) > 4:
                ax2.loglog([row[6]], [row[5][-1][1]], "s", mfc="none",
                           label=f"path tracing {row[4]} spp (equal time)")
        ax.set_title(f"{scene}, {motion} camera, 1 spp")
        ax.set_xlabel("frame")
        ax.set_ylabel("MSE of the indirect light")
        ax2.set_xlabel("s / frame")
        ax2.set_ylabel("MSE, last frame")
        ax.legend(fontsize=7)
        ax2.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "restir_gi_mse.png", dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--height", type=int, default=96)
    p.add_argument("--frames", type=int, default=16)
    p.add_argument("--max-depth", type=int, default=5)
    p.add_argument("--ref-spp", type=int, default=512)
    p.add_argument("--bias-chains", type=int, default=16)
    p.add_argument("--bias-frames", type=int, default=8)
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--no-denoise", action="store_true", help="skip the denoiser section")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--quick", action="store_true", help="a tiny smoke run (24x16, 3 frames)")
    p.add_argument("--scan", action="store_true",
                   help="only the equal-time scan of the reuse settings (restir_gi_scan.md)")
    p.add_argument("--scan-spp", type=int, nargs="+", default=[1])
    p.add_argument("--scan-set", choices=sorted(SCAN), default="focus")
    p.add_argument("--scan-reps", type=int, default=1, help="repetitions (other seeds) of each")
    args = p.parse_args(argv)
    if args.quick:
        args.width, args.height, args.frames, args.ref_spp = 24, 16, 3, 16
        args.bias_chains, args.bias_frames = 4, 2
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    st = Study(args)
    t0 = time.perf_counter()
    cmd = (f"python -m studies.restir_gi --width {args.width} --height {args.height} "
           f"--frames {args.frames} --max-depth {args.max_depth} --ref-spp {args.ref_spp} "
           f"--bias-chains {args.bias_chains} --bias-frames {args.bias_frames} "
           f"--scenes {' '.join(args.scenes)}" + (" --no-denoise" if args.no_denoise else ""))
    if args.scan:
        cmd = (f"python -m studies.restir_gi --scan --width {args.width} --height {args.height} "
               f"--frames {args.frames} --max-depth {args.max_depth} --ref-spp {args.ref_spp} "
               f"--scenes {' '.join(args.scenes)} --scan-spp {' '.join(map(str, args.scan_spp))} "
               f"--scan-set {args.scan_set} --scan-reps {args.scan_reps}")
        md = ["# ReSTIR GI reuse settings at equal time\n",
              f"Command: `{cmd}`. {args.width}x{args.height}, max_depth {args.max_depth}, "
              f"{args.frames} frames; MSE of the indirect light at the last frame against path "
              f"tracing at {args.ref_spp} spp. Every ReSTIR GI frame is rendered right after a "
              "path-traced frame at the same spp (one `tracer.Pipelines` pool of 2); times are "
              "medians of wall-clock s/frame of `tracer.render` on a 2-core machine shared "
              "with other jobs. Equal time (efficiency): MSE_pt t_pt / (MSE t), path tracing's "
              f"MSE the mean over its runs; MSE and times of a configuration: means over "
              f"{args.scan_reps} repetition(s) with other seeds.\n"]
        for scene in args.scenes:
            with tracer.Pipelines(get_scene(scene), 2) as pool:
                md += scan(st, scene, args.scan_spp, [{**c, "unbiased": u} for u in (False, True)
                                                      for c in SCAN[args.scan_set]],
                           pool, args.scan_reps)
        md.append(f"\nTotal scan time {time.perf_counter() - t0:.0f} s.\n")
        (out / f"restir_gi_scan_{args.scan_set}.md").write_text("\n".join(md))
        return 0
    md = ["# ReSTIR GI against path tracing\n",
          f"Command: `{cmd}`. ReSTIR GI ({reuse_settings()}): "
          "unbiased = balance-heuristic MIS weights with visibility rays, biased = sum-M "
          f"normalisation without them. {args.width}x{args.height}, max_depth {args.max_depth}; "
          f"reference: path tracing at {args.ref_spp} spp. MSE / relMSE of the indirect light "
          f"(the `indirect` buffer); the static camera is evaluated at every frame, the moving "
          f"one at frames {st.eval_moving}. Times: median wall-clock s/frame of `tracer.render` "
          "on a 2-core machine shared with other jobs.\n"]
    tables = {}
    for scene in args.scenes:
        with tracer.Pipelines(get_scene(scene), 2) as pool:
            for motion in ("static", "moving"):
                tab = sampling_table(st, scene, motion, pool)
                for spp, rows in tab.items():
                    tables.setdefault((scene, motion), {})[spp] = rows
                md += [f"\n## {scene}, {motion} camera\n",
                       "| spp | method | s/frame | MSE (last frame) | relMSE | MSE ratio "
                       "PT/GI, equal samples | PT spp at equal time | PT MSE equal time | "
                       "MSE ratio PT/GI, equal time |", "|---|---|---|---|---|---|---|---|---|"]
                for spp, rows in tab.items():
                    pt_err, pt_t, _ = rows["path tracing"]
                    md.append(f"| {spp} | path tracing | {pt_t:.3f} | {pt_err[-1][1]:.5f} | "
                              f"{pt_err[-1][2]:.4f} | | | | |")
                    for name in METHODS:
                        err, t, _, t_pt, n, eq_err, eq_t = rows[name]
                        md.append(f"| {spp} | {name} | {t:.3f} | {err[-1][1]:.5f} | "
                                  f"{err[-1][2]:.4f} | {pt_err[-1][1] / err[-1][1]:.1f}x | {n} "
                                  f"({eq_t:.3f} s) | {eq_err[-1][1]:.5f} | "
                                  f"{eq_err[-1][1] / err[-1][1]:.2f}x |")
                if motion == "static":
                    md.append("\nMSE of the indirect light per frame, 1 spp: " + "; ".join(
                        f"{name}: " + ", ".join(f"{e[1]:.4f}" for e in row[0])
                        for name, row in tab[1].items()) + ".\n")
        md += [f"\n### {scene}: bias (static camera, {args.bias_frames} frames, "
               f"{args.bias_chains} independent chains)\n",
               "| method | relative bias of the image mean | standard error |", "|---|---|---|"]
        for name, b, se in bias_rows(st, scene, args.bias_chains, args.bias_frames):
            md.append(f"| {name} | {b:+.4f} | {se:.4f} |")
        md.append(f"\nReference noise floor: the reference's own relative standard error is "
                  f"about {1 / np.sqrt(args.ref_spp * args.width * args.height):.1e} of a "
                  "pixel's noise, negligible against these.\n")
    plot(tables, out)
    md.append("\n![MSE against frame and time](restir_gi_mse.png)\n")
    if not args.no_denoise:
        md += ["\n## After denoising (relMSE of the colour, last frame)\n",
               "SVGF: `jaxdenoise.temporal.filter_sequence` with default parameters over the "
               "whole sequence; KPCN: the shipped model on the last frame (nan: no model).\n"]
        for scene in args.scenes:
            with tracer.Pipelines(get_scene(scene), 2) as pool:
                for motion in ("static", "moving"):
                    rows = denoised_rows(st, scene, motion, pool)
                    md += [f"\n### {scene}, {motion} camera\n",
                           "| input | s/frame | noisy | SVGF | KPCN |", "|---|---|---|---|---|"]
                    for row in rows:
                        md.append(f"| {row[0]} | {row[1]:.3f} | " +
                                  " | ".join(f"{v:.4g}" for v in row[2:]) + " |")
    md.append(f"\nTotal study time {time.perf_counter() - t0:.0f} s.\n")
    (out / "restir_gi.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
