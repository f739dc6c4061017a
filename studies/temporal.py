"""Temporal filtering: spatial-only SVGF filter vs SVGF vs SVGF + TAA on a camera-motion sequence.

Renders a sequence of the tracer's camera path (low spp, a new seed per frame so that the noise
is independent from frame to frame) and a per-frame reference (high spp, cached); the scene
``synthetic`` is instead the two-layer parallax sequence of ``jaxdenoise.temporal.synthetic``
(exact motion and exact references, a swaying camera and large disocclusions). It then filters
each sequence with: the spatial filter alone (``jaxdenoise.classical.SVGFSpatial`` on every
frame), SVGF (``jaxdenoise.temporal.SVGF``, weighted history lengths), SVGF with the maximum over
taps as the history length (the behaviour before the weighted-history fix), SVGF followed by TAA,
and TAA alone on the noisy frames. It reports per-frame relMSE against the per-frame reference, a
flicker measure (relMSE of the frame-to-frame difference against the reference's difference,
which is zero for a perfectly stable output whatever the camera motion), the error in a band
around the silhouettes (where edges move and history goes stale: ghosting), and the error of
pixels by the number of frames since they appeared (lag after a disocclusion).

Three more measurements follow. *Jitter*: the same sequences rendered with the tracer's Halton
(2, 3) camera jitter, filtered with TAA's un-jittering off, bilinear or Gaussian, scored against
the un-jittered references (the synthetic scene against box-filtered, 8x8 supersampled ones, so
that its aliased disc edge counts). *Weighted vs max history*: a paired comparison, over noise
seeds, on the pixels where the two history modes differ, on a fence sequence (a disocclusion per
bar and frame) with shading fixed on the surfaces and with shading that travels over them.
*Fitting*: SVGF's alpha and sigma_l fitted on the sequence (``jaxdenoise.temporal.fit_sequence``)
and scored on a held-out sequence of the same camera path with other noise.

Writes studies/results/temporal.md, temporal_*.csv and temporal_SCENE_*.png.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.classical import SVGFSpatial
from jaxdenoise.compose import compose
from jaxdenoise.io import write_png
from jaxdenoise.metrics import relmse
from jaxdenoise.progress import Progress
from jaxdenoise.temporal.fitting import fit_sequence
from jaxdenoise.temporal.reproject import ReprojectConfig, geometry_of, reproject
from jaxdenoise.temporal.sequence import run_sequence, stack_frames
from jaxdenoise.temporal.svgf import SVGF, SVGFConfig
from jaxdenoise.temporal.synthetic import layered_sequence
from jaxdenoise.temporal.taa import TAA, TAAConfig
from jaxdenoise.tonemap import to_png8
from jaxdenoise.xla import jit
from tracer import halton_jitter
from studies.common import Report, figure, parser, render_cached, save_figure, write_table

AGE_BUCKETS = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 10 ** 9))


def render_frames(scene, frames, size, spp, seed, cache, quiet=False, jitter=False):
    """Frames 0..frames-1 of ``scene``'s camera path, frame f with seed ``seed + f`` (and,
    with ``jitter``, the camera's Halton jitter of frame f: ``tracer.halton_jitter(f)``).

    direct/indirect are dropped so that every method filters the same combined colour, and
    ``Frame.jitter`` too (a cached render has none): ``run_methods`` gives TAA the jitter."""
    out = []
    opts = {"jitter": True} if jitter else {}
    with Progress(frames, f"{scene} {size[1]}x{size[0]} {spp}spp", quiet=quiet) as bar:
        for f in range(frames):
            frame, _ = render_cached(scene, spp=spp, size=size, seed=seed + f, frame=f,
                                     cache=cache, **opts)
            out.append(frame._replace(direct=None, indirect=None, direct_variance=None,
                                      indirect_variance=None, jitter=None))
            bar.update(1)
    return out


def pixel_ages(frames) -> np.ndarray:
    """(T, H, W) frames since each pixel's surface became visible (1 = appeared this frame),
    from a strict reprojection (bilinear taps only, no 3x3 fallback) of the frames' geometry."""
    strict = ReprojectConfig(fallback=False)
    ages = [np.ones(frames[0].shape)]
    for prev, cur in zip(frames[:-1], frames[1:]):
        ones = jnp.ones(cur.shape + (1,))
        r = reproject(ones, jnp.asarray(ages[-1]), geometry_of(prev), geometry_of(cur),
                      jnp.asarray(cur.motion), strict)
        ages.append(np.where(np.asarray(r.valid), np.round(np.asarray(r.history_len)) + 1, 1))
    return np.stack(ages)


def dilate(mask: np.ndarray, radius: int = 1) -> np.ndarray:
    """(H, W) bool grown by ``radius`` pixels (4-neighbour steps)."""
    for _ in range(radius):
        b = mask.copy()
        b[1:] |= mask[:-1]
        b[:-1] |= mask[1:]
        b[:, 1:] |= mask[:, :-1]
        b[:, :-1] |= mask[:, 1:]
        mask = b
    return mask


def edge_band(frame, radius: int = 1) -> np.ndarray:
    """(H, W) pixels within ``radius`` of an object-id change: silhouettes and creases."""
    oid = frame.objectid[..., 0].astype(np.int64)
    edge = np.zeros(oid.shape, bool)
    edge[:, 1:] |= oid[:, 1:] != oid[:, :-1]
    edge[:, :-1] |= oid[:, 1:] != oid[:, :-1]
    edge[1:] |= oid[1:] != oid[:-1]
    edge[:-1] |= oid[1:] != oid[:-1]
    return dilate(edge, radius)


EMITTER_RADIANCE = 2.0  # reference pixels above this mean radiance: the light sources


def near_emitters(frame) -> np.ndarray:
    """(H, W) the light sources of a reference frame (mean radiance > EMITTER_RADIANCE) and
    the pixels next to them, where the relMSE of an edge shifted by a sub-pixel jitter is
    dominated by the dark side's small denominator."""
    return dilate(np.mean(frame.color, -1) > EMITTER_RADIANCE, 1)


def relmse_map(out, ref) -> np.ndarray:
    """(..., H, W, 3) -> (..., H, W): the per-pixel relMSE (mean over channels)."""
    return np.mean((out - ref) ** 2 / (ref ** 2 + 0.01), -1)


def measures(out, refs, ages, bands, affected) -> dict:
    """Per-frame relMSE and flicker, and the pooled band / affected / age-bucket errors."""
    ref = np.stack([r.color for r in refs])
    per_frame = np.array([float(relmse(out[t], ref[t])) for t in range(len(ref))])
    flicker = np.array([np.nan] + [float(relmse(out[t] - out[t - 1] + ref[t - 1], ref[t]))
                                   for t in range(1, len(ref))])
    err = relmse_map(out, ref)
    m = {"per_frame": per_frame, "flicker": flicker, "band": float(err[bands].mean()),
         "affected": float(err[affected].mean()) if affected.any() else float("nan")}
    for lo, hi in AGE_BUCKETS:
        sel = (ages >= lo) & (ages <= hi)
        sel[0] = False  # frame 0: every pixel is new, a different situation from a disocclusion
        m[f"age {lo}-{hi}" if hi < 10 ** 9 else f"age >={lo}"] = (
            float(err[sel].mean()) if sel.any() else float("nan"))
        m[f"n {lo}"] = int(sel.sum())
    return m


SVGF_CONFIGS = {  # name -> SVGF denoiser (defaults; the configuration differs)
    "SVGF": SVGF(),
    "SVGF, max history (before fix)": SVGF(config=SVGFConfig(
        reproject=ReprojectConfig(history="max"))),
}
TAA_CONFIGS = {  # name -> (source, TAA denoiser); TAA runs as its own scan over its source
    "SVGF + TAA": ("SVGF", TAA()),
    "SVGF + TAA, RGB clip": ("SVGF", TAA(config=TAAConfig(color_space="rgb"))),
    "TAA only": ("noisy input", TAA()),
}

# every frame of a stacked sequence through one spatial denoiser (an argument: compiled once)
_per_frame = jit(jax.vmap(lambda d, f: d(f).color, in_axes=(None, 0)))


def _spatial(frames):
    return np.asarray(_per_frame(SVGFSpatial(), frames))


def _svgf(d, frames):
    """(T, H, W, 3) colour and (T, H, W) history lengths of SVGF denoiser ``d``."""
    out, states = run_sequence(d, frames, return_states=True)
    return np.asarray(out.color), np.asarray(states.history_len)


def run_methods(noisy, quiet=False, jitter=None, taa_configs=TAA_CONFIGS) -> dict:
    """name -> (T, H, W, 3) output, name -> seconds (compile included), and name -> (T, H, W)
    history lengths of the SVGF runs. ``jitter``: (T, 2) camera jitter, given to TAA."""
    frames = stack_frames(noisy)
    outs, secs, hist = {"noisy input": np.asarray(frames.color)}, {}, {}
    with Progress(len(SVGF_CONFIGS) + len(taa_configs) + 1, "filtering", quiet=quiet,
                  delay=0.0) as bar:
        t = time.perf_counter()
        outs["spatial only (svgf_spatial)"] = _spatial(frames)
        secs["spatial only (svgf_spatial)"] = time.perf_counter() - t
        bar.update(1)
        for name, d in SVGF_CONFIGS.items():
            t = time.perf_counter()
            outs[name], hist[name] = _svgf(d, frames)
            secs[name] = time.perf_counter() - t
            bar.update(1)
        # TAA as its own scan over its source: the same as SVGF + TAA in one scan, fewer
        # compilations; the camera jitter travels in the frames
        jitter = None if jitter is None else jnp.asarray(jitter, jnp.float32)
        for name, (src, taa) in taa_configs.items():
            t = time.perf_counter()
            src_frames = frames._replace(color=jnp.asarray(outs[src]), jitter=jitter)
            outs[name] = np.asarray(run_sequence(taa, src_frames).color)
            secs[name] = time.perf_counter() - t + secs.get(src, 0.0)
            bar.update(1)
    return outs, secs, hist


def affected_pixels(hist) -> np.ndarray:
    """(T, H, W) pixel-frames where the weighted and the max history lengths differ by more
    than half a frame and one of them is below 5: the only place the mode changes anything
    (alpha = max(0.2, 1/h) is 0.2 from h = 5 on; the 7x7 variance estimate is used below 4)."""
    h_w, h_m = hist["SVGF"], hist["SVGF, max history (before fix)"]
    return (np.abs(h_w - h_m) > 0.5) & (np.minimum(h_w, h_m) < 5)


SYNTHETIC = dict(pan=9.0, z_fg=3.0, z_bg=12.0, noise=0.5, period=30.0)  # disc 3, wall 0.75 px/frame


def sequences(scene, args, seed=None, jitter=False):
    """(noisy frames, reference frames, (T, 2) jitter or None) of one scene."""
    size, seed = (args.size, args.size), args.seed if seed is None else seed
    jit = np.array([halton_jitter(f) for f in range(args.frames)], np.float32) if jitter else None
    if scene == "synthetic":
        # with jitter the reference is box filtered (8x8 samples), the anti-aliased image
        noisy, refs = layered_sequence(args.frames, args.size, args.size, radius=args.size / 5,
                                       seed=seed, jitter=jit, supersample=8 if jitter else 1,
                                       **SYNTHETIC)
        return noisy, refs, jit
    noisy = render_frames(scene, args.frames, size, args.spp, seed, args.cache, jitter=jitter)
    refs = render_frames(scene, args.frames, size, args.ref_spp, 10_000 + args.seed, args.cache)
    return noisy, refs, jit


NAMES = ["noisy input", "spatial only (svgf_spatial)", "SVGF", "SVGF, max history (before fix)",
         "SVGF + TAA", "SVGF + TAA, RGB clip", "TAA only"]
SHORT = dict(zip(NAMES, ["noisy", "spatial", "SVGF", "SVGF max-h", "SVGF+TAA", "SVGF+TAA rgb",
                         "TAA"]))


def study_scene(scene, args, report):
    noisy, refs, _ = sequences(scene, args)
    # ages and edges from the references' geometry: their depth and normals average many
    # samples, so edge pixels do not count as new every frame the way noisy AOVs make them
    ages = pixel_ages(refs)
    bands = np.stack([edge_band(f) for f in refs])
    outs, secs, hist = run_methods(noisy)
    affected = affected_pixels(hist)
    ms = {name: measures(o, refs, ages, bands, affected) for name, o in outs.items()}
    steady = slice(min(8, args.frames - 1), None)
    rows = []
    for name in NAMES:
        m = ms[name]
        rows.append({"method": name, "relMSE (all frames)": np.mean(m["per_frame"]),
                     f"relMSE (frames >= {steady.start})": np.mean(m["per_frame"][steady]),
                     "flicker": np.nanmean(m["flicker"]),
                     "edge band relMSE": m["band"], "affected px relMSE": m["affected"],
                     **{k: v for k, v in m.items() if k.startswith("age")},
                     "seconds": secs.get(name, 0.0)})
    stem = f"{report.name}_{scene}"
    report.text(f"## {scene}")
    if scene != "synthetic":
        floor = np.mean([np.mean(r.variance[..., 0] / (np.mean(r.color, -1) ** 2 + 0.01))
                         for r in refs])
        report.text(f"Reference noise floor: the {args.ref_spp} spp references are themselves "
                    f"noisy; their own relMSE, estimated from their variance buffer, is about "
                    f"{floor:.2g} (shared by every method; it also enters the flicker twice).")
    cols = list(rows[0].keys())
    report.table(rows, cols, stem=stem)
    counts = [(c, ms["SVGF"][f"n {lo}"]) for c, (lo, _) in
              zip([c for c in cols if c.startswith("age")], AGE_BUCKETS)]
    report.text("Pixels per age bucket (pooled over frames 1..): "
                + ", ".join(f"{k}: {v}" for k, v in counts) + f". Affected pixels (weighted and "
                f"max history lengths differ by > 0.5 frame, one below 5): "
                f"{100 * affected.mean():.2f}% of the pixel-frames.")
    per_frame_rows = [{"frame": t, **{n: ms[n]["per_frame"][t] for n in NAMES},
                       **{f"flicker {n}": ms[n]["flicker"][t] for n in NAMES}}
                      for t in range(args.frames)]
    write_table(per_frame_rows, list(per_frame_rows[0].keys()),
                report.out / f"{stem}_per_frame.csv")

    fig, ax = figure(1, 2, figsize=(11, 4))
    for n in NAMES:
        ax[0].semilogy(ms[n]["per_frame"], label=n)
        ax[1].semilogy(ms[n]["flicker"], label=n)
    ax[0].set(xlabel="frame", ylabel="relMSE", title=f"{scene}: error per frame")
    ax[1].set(xlabel="frame", ylabel="relMSE of the frame difference", title="flicker")
    ax[0].legend(fontsize=7)
    report.image(save_figure(fig, report.out / f"{stem}_curves.png"),
                 f"{scene}: per-frame error and flicker")

    t_show = int(np.argmax([(a == 1).sum() for a in ages[1:]])) + 1  # most new pixels
    ref = refs[t_show].color
    tiles = [(f"{SHORT[n]} {float(relmse(outs[n][t_show], ref)):.4f}", to_png8(outs[n][t_show]))
             for n in NAMES] + [("reference", to_png8(ref))]
    errs = {n: relmse_map(outs[n][t_show], ref) for n in NAMES}
    scale = max(float(np.percentile(errs["spatial only (svgf_spatial)"], 99)), 1e-6)
    tiles += [(f"err {SHORT[n]}", to_png8(np.repeat(np.clip(errs[n] / scale, 0, 1)[..., None], 3, -1)))
              for n in NAMES]
    tiles += [("new (age 1)", to_png8(np.repeat((ages[t_show] == 1)[..., None] * 1.0, 3, -1)))]
    path = report.out / f"{stem}_frames.png"
    write_png(path, compose(tiles, columns=8))
    report.image(path, f"{scene}, frame {t_show}: outputs, relMSE maps (one scale), new pixels")
    return rows


JITTER_TAA = {f"{src} + TAA, un-jitter {mode}": (src, TAA(config=TAAConfig(unjitter=mode)))
              for src in ("SVGF", "noisy input") for mode in ("none", "bilinear", "gaussian")}


def study_jitter(scene, args, report):
    """Un-jittered and jittered inputs, TAA with each un-jitter kernel, against un-jittered
    (for the synthetic scene: box-filtered) references; the edge band is where aliasing is."""
    rows = []
    _, refs, _ = sequences(scene, args, jitter=True)  # un-jittered (synthetic: box-filtered)
    ref = np.stack([r.color for r in refs])
    bands = np.stack([edge_band(f) for f in refs])
    lights = np.stack([near_emitters(f) for f in refs])
    for jittered in (False, True):
        noisy, _, jit = sequences(scene, args, jitter=jittered)
        taa = {k: v for k, v in JITTER_TAA.items() if jittered or k.endswith("bilinear")}
        outs, _, _ = run_methods(noisy, jitter=jit, taa_configs=taa, quiet=True)
        for name in ["spatial only (svgf_spatial)", "SVGF", *taa]:
            err = relmse_map(outs[name], ref)
            flicker = np.mean([float(relmse(outs[name][t] - outs[name][t - 1] + ref[t - 1], ref[t]))
                               for t in range(1, len(ref))])
            label = name if jittered else name.replace(", un-jitter bilinear", "")
            rows.append({"camera": "jittered" if jittered else "fixed", "method": label,
                         "relMSE (all frames)": float(err.mean()),
                         "edge band relMSE": float(err[bands].mean()),
                         "interior relMSE": float(err[~bands].mean()),
                         "edge band relMSE, away from lights": float(err[bands & ~lights].mean()),
                         "share of the error next to lights": float(err[lights].sum() / err.sum()),
                         "flicker": flicker})
    report.text(f"### {scene}: camera jitter",
                f"*Next to lights*: the light sources of the reference (mean radiance > "
                f"{EMITTER_RADIANCE}) and their 4-neighbours, {100 * lights.mean():.2f}% of the "
                f"pixel-frames.")
    report.table(rows, list(rows[0].keys()), stem=f"{report.name}_{scene}_jitter")
    return rows


def study_history(args, report, seeds=(0, 1, 2, 3)):
    """Weighted vs max history lengths, paired over noise seeds, on a fence sequence."""
    rows = []
    for speed in (0.0, 0.3):
        diffs, r_w, r_m, a_w, a_m, frac = [], [], [], [], [], []
        for seed in seeds:
            noisy, refs = layered_sequence(args.frames, args.size, args.size, radius=1.5,
                                           bars=8.0, seed=seed, shading_speed=speed, **SYNTHETIC)
            frames = stack_frames(noisy)
            ref = np.stack([r.color for r in refs])
            outs = {}
            for name, d in SVGF_CONFIGS.items():
                color, history_len = _svgf(d, frames)
                outs[name] = (relmse_map(color, ref), history_len)
            aff = affected_pixels({k: v[1] for k, v in outs.items()})
            e_w, e_m = outs["SVGF"][0], outs["SVGF, max history (before fix)"][0]
            r_w.append(e_w[aff].mean())
            r_m.append(e_m[aff].mean())
            a_w.append(e_w.mean())
            a_m.append(e_m.mean())
            diffs.append(e_m[aff].mean() - e_w[aff].mean())
            frac.append(aff.mean())
        d = np.array(diffs)
        rows.append({"shading": "travelling (0.3 rad/frame)" if speed else "fixed on surfaces",
                     "affected px": f"{100 * np.mean(frac):.1f}%",
                     "weighted: affected relMSE": np.mean(r_w), "max: affected relMSE": np.mean(r_m),
                     "max - weighted": d.mean(), "+- s.e.": d.std(ddof=1) / np.sqrt(len(d)),
                     "max - weighted (relative)": d.mean() / np.mean(r_w),
                     "seeds with weighted better": f"{int((d > 0).sum())} of {len(d)}",
                     "weighted: all px relMSE": np.mean(a_w), "max: all px relMSE": np.mean(a_m)})
    report.text("## Weighted vs max history lengths (paired)",
                f"Synthetic fence: bars 3 px wide every 8 px at depth 3 in front of a wall at "
                f"depth 12, the camera swaying as in `synthetic` (bars up to 3 px/frame): "
                f"{args.frames} frames of {args.size}x{args.size}, seeds {list(seeds)}, the same "
                f"noise for both modes. *Affected px*: pixel-frames where the two runs' history "
                f"lengths differ by > 0.5 frame and one is below 5 (the boundaries of freshly "
                f"disoccluded strips, next to old history). s.e.: standard error of the paired "
                f"difference over the seeds.")
    report.table(rows, list(rows[0].keys()), stem=f"{report.name}_history")
    return rows


def study_fit(scene, args, report, steps=10):
    """Fit SVGF's alpha and sigma_l on the sequence; score on a held-out noise seed."""
    noisy, refs, _ = sequences(scene, args)
    held, held_refs, _ = sequences(scene, args, seed=args.seed + 1000)
    r = fit_sequence(SVGF(), noisy, refs, free=("alpha", "sigma_l"),
                     held_out=(held, held_refs), max_steps=steps, quiet=False)
    rep = r.report
    return {"scene": scene, "fitted alpha": float(r.params["alpha"]),
            "fitted sigma_l": float(r.params["sigma_l"]),
            "train relMSE, defaults": rep["initial_loss"], "train relMSE, fitted": rep["train_loss"],
            "held-out relMSE, defaults": rep["held_out_initial_loss"],
            "held-out relMSE, fitted": rep["held_out_loss"],
            "held-out change": rep["held_out_loss"] / rep["held_out_initial_loss"] - 1,
            "L-BFGS steps": rep["iterations"], "seconds": rep["time_s"]}


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell", "thin", "synthetic"],
                   help="tracer scenes and/or 'synthetic' (default %(default)s)")
    p.add_argument("--frames", type=int, default=30, help="sequence length (default %(default)s)")
    p.add_argument("--size", type=int, default=48, help="image side in pixels (default %(default)s)")
    p.add_argument("--spp", type=int, default=2, help="samples per pixel of the noisy frames")
    p.add_argument("--ref-spp", type=int, default=256, help="samples per pixel of the references")
    p.add_argument("--seed", type=int, default=100, help="seed of frame 0 (frame f: seed + f)")
    p.add_argument("--fit-steps", type=int, default=10, help="L-BFGS steps of the sequence fits")
    p.add_argument("--skip", nargs="*", default=[], choices=["jitter", "history", "fit"],
                   help="sections to leave out")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.size, args.ref_spp, args.fit_steps = 6, 16, 16, 2
    report = Report("temporal" if not args.quick else "temporal_quick", args.out,
                    {"scenes": " ".join(args.scenes), "frames": args.frames,
                     "size": f"{args.size}x{args.size}", "spp": args.spp,
                     "ref_spp": args.ref_spp, "seed": args.seed, "fit_steps": args.fit_steps},
                    title="Temporal filtering: spatial-only vs SVGF vs SVGF + TAA")
    report.text(
        "All errors are relMSE = mean((x - r)^2 / (r^2 + 0.01)) against the per-frame "
        "reference. *flicker*: relMSE of the frame-to-frame difference, i.e. of "
        "x_t - x_{t-1} + r_{t-1} against r_t (0 for an output that changes exactly as the "
        "reference does, whatever the camera motion). *edge band*: pixels within 1 px of an "
        "object-id change (moving silhouettes: ghosting). *affected px*: pixel-frames where "
        "the weighted and the max history lengths differ (see the paired section). *age a-b*: "
        "pixels whose surface has been visible for a..b frames (strict reprojection of the "
        "reference geometry; frame 0 excluded), so `age 1-1` is the first frame after a "
        "disocclusion (lag). seconds: wall time including compilation (the compiled functions "
        "are reused across scenes), on a shared machine at nice 15.",
        "SVGF and TAA use their defaults (alpha 0.2, 5 a-trous levels, level-0 feedback, "
        "history cap 32, object-id stops; TAA alpha 0.1, variance clipping gamma 1, blending "
        "on Reinhard-weighted colour, no sharpening, clip box in "
        f"{TAAConfig().color_space.replace('ycocg', 'YCoCg')} unless the row says RGB). "
        "The spatial-only row is `SVGFSpatial` (the `svgf_spatial` method) with the "
        "tracer's per-pixel variance. Every method filters the combined colour (the "
        "direct/indirect split is dropped).",
        "The tracer box-filters every pixel (its samples are spread uniformly over it), so its "
        "frames are anti-aliased on average; in the main tables the camera is not jittered "
        "and TAA works as a temporal stabiliser and accumulator. The jitter sections render "
        "the same camera path with the Halton (2, 3) sub-pixel jitter. Frame f uses seed "
        "`seed + f`.")
    summary = {}
    for scene in args.scenes:
        summary[scene] = study_scene(scene, args, report)
        if "jitter" not in args.skip:
            summary[scene + " jitter"] = study_jitter(scene, args, report)
    heads = [{"scene": scene, "method": r["method"],
              **{k: r[k] for k in ("relMSE (all frames)", "flicker", "edge band relMSE",
                                   "age 1-1", "age 2-2")}}
             for scene in args.scenes for r in summary[scene]
             if r["method"] in ("spatial only (svgf_spatial)", "SVGF", "SVGF + TAA")]
    report.text("## Headlines", "From the scene tables above: spatial-only filtering, SVGF and "
                "SVGF + TAA (defaults), fixed camera. `age 1-1` / `age 2-2`: the first / second "
                "frame after a pixel's surface appears (lag after disocclusion).")
    report.table(heads, list(heads[0].keys()), stem=f"{report.name}_headlines")
    if "history" not in args.skip:
        summary["history"] = study_history(args, report)
    if "fit" not in args.skip:
        rows = [study_fit(scene, args, report, args.fit_steps) for scene in args.scenes]
        report.text("## Fitting alpha and sigma_l on a sequence",
                    f"`fit_sequence` (L-BFGS, {args.fit_steps} steps at most, from the defaults "
                    "alpha 0.2, sigma_l 4) on SVGF's output over the whole sequence (the loss is "
                    "the mean per-frame relMSE, its gradient through the lax.scan); held out: "
                    f"the same camera path and references, noise seeds {args.seed + 1000}+f.")
        report.table(rows, list(rows[0].keys()), stem=f"{report.name}_fit")
        summary["fit"] = rows
    print(report.write())
    for scene, rows in summary.items():
        for r in rows:
            print(scene, {k: (round(float(v), 5) if isinstance(v, (float, np.floating)) else v)
                          for k, v in r.items()})


if __name__ == "__main__":
    sys.exit(main())
