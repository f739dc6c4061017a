"""Learned temporal denoising: the recurrent denoising autoencoder (``jaxdenoise.rae``, Chaitanya
et al. 2017) against SVGF + TAA, KPCN frame by frame and OIDN frame by frame, on camera-motion
sequences of the built-in scenes (none of which the RAE or KPCN trained on).

Each scene's camera path (``tracer.scenes``) is rendered for ``--frames`` frames at each
``--spps`` (frame f with seed ``seed + 100 spp + f``) with a per-frame reference (``--ref-spp``),
as ``studies.temporal`` renders them (``render_frames``: the direct/indirect split dropped, no
camera jitter). Methods:

- RAE: ``jaxdenoise.temporal.filter_sequence(registry.load("rae"), frames)`` (one ``lax.scan``);
- SVGF + TAA: ``Chain((SVGF(), TAA()))`` with their defaults (the library's temporal pipeline);
- KPCN per frame: ``registry.load("kpcn")`` on every frame alone;
- OIDN per frame: Intel Open Image Denoise (``pyoidn``, HDR, albedo and normal auxiliaries,
  ``studies.peers``) on every frame alone; left out when the package is absent.

Scores: per-frame relMSE against the per-frame reference and its mean; flicker, as in
``studies.temporal``: the relMSE of x_t - x_{t-1} + r_{t-1} against r_t (0 for an output whose
frame-to-frame change is the reference's), averaged over t >= 1.

Writes studies/results/learned_temporal.md, learned_temporal.csv (means),
learned_temporal_per_frame.csv and learned_temporal.png (relMSE per frame).
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np

from jaxdenoise import registry
from jaxdenoise.metrics import relmse
from jaxdenoise.temporal import SVGF, TAA, Chain, filter_sequence
from studies.common import Report, denoise_color, figure, parser, save_figure, write_table
from studies.temporal import render_frames

METHODS = ("noisy input", "RAE", "SVGF + TAA", "KPCN per frame", "OIDN per frame")


def _per_frame(d, frames) -> np.ndarray:
    run = denoise_color()
    return np.stack([np.asarray(run(d, f)) for f in frames])


def _oidn(frames):
    from studies.peers import available, runner
    if "oidn_aux" not in available():
        return None
    return np.stack([np.asarray(runner("oidn_aux", f)(), np.float32) for f in frames])


def run_methods(noisy, rae, kpcn) -> tuple[dict, dict]:
    """name -> (T, H, W, 3) output, name -> seconds (compilation included)."""
    outs, secs = {"noisy input": np.stack([f.color for f in noisy])}, {}
    jobs = {"RAE": lambda: filter_sequence(rae, noisy).color,
            "SVGF + TAA": lambda: filter_sequence(Chain((SVGF(), TAA())), noisy).color,
            "KPCN per frame": lambda: _per_frame(kpcn, noisy),
            "OIDN per frame": lambda: _oidn(noisy)}
    for name, job in jobs.items():
        t = time.perf_counter()
        out = job()
        if out is not None:
            outs[name], secs[name] = np.asarray(out, np.float32), time.perf_counter() - t
    return outs, secs


def scores(out, ref) -> tuple[np.ndarray, np.ndarray]:
    """(T,) relMSE per frame and (T - 1,) flicker of frames 1.."""
    per_frame = np.array([float(relmse(out[t], ref[t])) for t in range(len(ref))])
    flicker = np.array([float(relmse(out[t] - out[t - 1] + ref[t - 1], ref[t]))
                        for t in range(1, len(ref))])
    return per_frame, flicker


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell", "whiteroom", "thin"])
    p.add_argument("--frames", type=int, default=30, help="sequence length (default %(default)s)")
    p.add_argument("--size", type=int, default=96, help="image side (default %(default)s)")
    p.add_argument("--spps", type=int, nargs="+", default=[1, 2], help="noisy spp")
    p.add_argument("--ref-spp", type=int, default=256, help="samples of the references")
    p.add_argument("--seed", type=int, default=100, help="seed of frame 0")
    p.add_argument("--model", default="rae", help="RAE model: a name or a .jdn path")
    p.add_argument("--render-only", action="store_true", help="render (cache) and stop")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.size, args.ref_spp, args.scenes = 4, 32, 16, args.scenes[:1]
    size = (args.size, args.size)
    seqs = {}
    for scene in args.scenes:
        refs = render_frames(scene, args.frames, size, args.ref_spp, 10_000 + args.seed,
                             args.cache)
        for spp in args.spps:
            noisy = render_frames(scene, args.frames, size, spp, args.seed + 100 * spp,
                                  args.cache)
            seqs[scene, spp] = (noisy, np.stack([r.color for r in refs]))
    if args.render_only:
        return 0
    rae, kpcn = registry.load(args.model), registry.load("kpcn")
    name = "learned_temporal" if not args.quick else "learned_temporal_quick"
    report = Report(name, args.out, {"scenes": " ".join(args.scenes), "frames": args.frames,
                                     "size": f"{args.size}x{args.size}", "spps": args.spps,
                                     "ref_spp": args.ref_spp, "seed": args.seed,
                                     "model": args.model},
                    title="Learned temporal denoising: RAE vs SVGF + TAA, KPCN and OIDN")
    meta = registry.load_file(registry.shipped_path("rae") if args.model == "rae"
                              else args.model)[1]
    report.text(
        "relMSE = mean((x - r)^2 / (r^2 + 0.01)) per frame against the per-frame reference, "
        "averaged over the frames; *flicker*: relMSE of x_t - x_{t-1} + r_{t-1} against r_t, "
        "averaged over t >= 1 (0 when the output changes exactly as the reference does). "
        "Seconds: wall time of the whole sequence, compilation included, on a shared 2-core "
        "machine (not a speed comparison).",
        f"RAE model: `{meta.get('command', args.model)}` ({meta.get('train_clips', '?')} "
        f"training clips of {meta.get('size', '?')}x{meta.get('size', '?')}, "
        f"{meta.get('steps_run', '?')} steps, best at {meta.get('best_step', '?')}); "
        f"configuration: `{rae.config}`" + (f"; {meta['note']}" if meta.get("note") else "") +
        ".")
    rows, per_frame_rows, curves = [], [], {}
    for (scene, spp), (noisy, ref) in seqs.items():
        outs, secs = run_methods(noisy, rae, kpcn)
        for m in METHODS:
            if m not in outs:
                continue
            pf, fl = scores(outs[m], ref)
            curves[scene, spp, m] = pf
            rows.append({"scene": scene, "spp": spp, "method": m, "relMSE (mean)": pf.mean(),
                         "relMSE (frames >= 8)": pf[8:].mean() if len(pf) > 8 else np.nan,
                         "flicker": fl.mean(), "seconds": secs.get(m, 0.0)})
            per_frame_rows += [{"scene": scene, "spp": spp, "method": m, "frame": t,
                                "relMSE": pf[t], "flicker": fl[t - 1] if t else np.nan}
                               for t in range(len(pf))]
        jax.clear_caches()
    report.table(rows, list(rows[0].keys()))
    write_table(per_frame_rows, list(per_frame_rows[0].keys()),
                report.out / f"{name}_per_frame.csv")
    verdict = []
    for scene, spp in seqs:
        get = {r["method"]: r for r in rows if r["scene"] == scene and r["spp"] == spp}
        rae_r, svgf = get["RAE"], get["SVGF + TAA"]
        lower = rae_r["relMSE (mean)"] < svgf["relMSE (mean)"]
        line = (f"- {scene} {spp} spp: RAE relMSE {rae_r['relMSE (mean)']:.4g} vs SVGF + TAA "
                f"{svgf['relMSE (mean)']:.4g} ({'lower' if lower else 'NOT lower'}); "
                f"flicker {rae_r['flicker']:.4g} vs {svgf['flicker']:.4g} "
                f"({'at most' if rae_r['flicker'] <= svgf['flicker'] else 'ABOVE'})")
        if "OIDN per frame" in get:
            o = get["OIDN per frame"]
            line += (f"; OIDN per frame relMSE {o['relMSE (mean)']:.4g}, flicker "
                     f"{o['flicker']:.4g}")
        verdict.append(line)
    report.text("## Targets", "RAE against SVGF + TAA (target: lower mean relMSE and at most "
                "its flicker on every scene) and OIDN per frame (goal: below in both):",
                "\n".join(verdict))
    fig, ax = figure(len(args.spps), len(args.scenes), figsize=(4 * len(args.scenes),
                                                                3.2 * len(args.spps)),
                     squeeze=False)
    for (scene, spp, m), pf in curves.items():
        a = ax[args.spps.index(spp)][args.scenes.index(scene)]
        a.semilogy(pf, label=m)
        a.set(title=f"{scene}, {spp} spp", xlabel="frame", ylabel="relMSE")
    ax[0][0].legend(fontsize=7)
    report.image(save_figure(fig, report.out / f"{name}.png"), "relMSE per frame")
    print(report.write())
    for r in rows:
        print({k: (round(float(v), 5) if isinstance(v, (float, np.floating)) else v)
               for k, v in r.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
