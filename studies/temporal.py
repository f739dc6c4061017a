"""Temporal filtering: spatial-only SVGF filter vs SVGF vs SVGF + TAA on a camera-motion sequence.

Renders a sequence of the tracer's camera path (low spp, a new seed per frame so that the noise
is independent from frame to frame) and a per-frame reference (high spp, cached); the scene
``synthetic`` is instead the two-layer parallax sequence of ``jaxdenoise.temporal.synthetic``
(exact motion and exact references, a swaying camera and large disocclusions). It then filters
each sequence with: the spatial filter alone (the registry's ``svgf_spatial`` on every frame), SVGF
(``jaxdenoise.temporal``, weighted history lengths), SVGF with the maximum over taps as the
history length (the behaviour before the weighted-history fix), SVGF followed by TAA, and TAA
alone on the noisy frames. It reports per-frame relMSE against the per-frame reference, a
flicker measure (relMSE of the frame-to-frame difference against the reference's difference,
which is zero for a perfectly stable output whatever the camera motion), the error in a band
around the silhouettes (where edges move and history goes stale: ghosting), and the error of
pixels by the number of frames since they appeared (lag after a disocclusion).

Writes studies/results/temporal.md, temporal_SCENE*.csv and temporal_SCENE_*.png.
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.compose import compose
from jaxdenoise.io import write_png
from jaxdenoise.methods import get_method
from jaxdenoise.metrics import relmse
from jaxdenoise.progress import Progress
from jaxdenoise.temporal.reproject import ReprojectConfig, geometry_of, reproject
from jaxdenoise.temporal.sequence import SequenceConfig, default_params, run_sequence, stack_frames
from jaxdenoise.temporal.svgf import SVGFConfig
from jaxdenoise.temporal.synthetic import layered_sequence
from jaxdenoise.temporal.taa import TAAConfig
from jaxdenoise.tonemap import to_png8
from studies.common import Report, figure, parser, render_cached, save_figure, write_table

AGE_BUCKETS = ((1, 1), (2, 2), (3, 4), (5, 8), (9, 10 ** 9))


def render_frames(scene, frames, size, spp, seed, cache, quiet=False):
    """Frames 0..frames-1 of ``scene``'s camera path, frame f with seed ``seed + f``.

    direct/indirect are dropped so that every method filters the same combined colour."""
    out = []
    with Progress(frames, f"{scene} {size[1]}x{size[0]} {spp}spp", quiet=quiet) as bar:
        for f in range(frames):
            frame, _ = render_cached(scene, spp=spp, size=size, seed=seed + f, frame=f,
                                     cache=cache)
            out.append(frame._replace(direct=None, indirect=None, direct_variance=None,
                                      indirect_variance=None))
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


def edge_band(frame, radius: int = 1) -> np.ndarray:
    """(H, W) pixels within ``radius`` of an object-id change: silhouettes and creases."""
    oid = frame.objectid[..., 0].astype(np.int64)
    edge = np.zeros(oid.shape, bool)
    edge[:, 1:] |= oid[:, 1:] != oid[:, :-1]
    edge[:, :-1] |= oid[:, 1:] != oid[:, :-1]
    edge[1:] |= oid[1:] != oid[:-1]
    edge[:-1] |= oid[1:] != oid[:-1]
    band = edge.copy()
    for _ in range(radius):
        b = band.copy()
        b[1:] |= band[:-1]
        b[:-1] |= band[1:]
        b[:, 1:] |= band[:, :-1]
        b[:, :-1] |= band[:, 1:]
        band = b
    return band


def measures(out, refs, ages, bands) -> dict:
    """Per-frame relMSE and flicker, and the pooled band / age-bucket errors of one output."""
    ref = np.stack([r.color for r in refs])
    per_frame = np.array([float(relmse(out[t], ref[t])) for t in range(len(ref))])
    flicker = np.array([np.nan] + [float(relmse(out[t] - out[t - 1] + ref[t - 1], ref[t]))
                                   for t in range(1, len(ref))])
    m = {"per_frame": per_frame, "flicker": flicker,
         "band": float(relmse(out[bands], ref[bands]))}
    for lo, hi in AGE_BUCKETS:
        sel = (ages >= lo) & (ages <= hi)
        sel[0] = False  # frame 0: every pixel is new, a different situation from a disocclusion
        m[f"age {lo}-{hi}" if hi < 10 ** 9 else f"age >={lo}"] = (
            float(relmse(out[sel], ref[sel])) if sel.any() else float("nan"))
        m[f"n {lo}"] = int(sel.sum())
    return m


def run_methods(noisy, quiet=False) -> dict:
    """name -> (T, H, W, 3) output, name -> seconds (compile included), and name -> (T, H, W)
    history lengths of the SVGF runs."""
    frames = stack_frames(noisy)
    outs, secs, hist = {"noisy input": np.asarray(frames.color)}, {}, {}
    spatial = get_method("svgf_spatial")
    p_spatial = spatial.default_params()
    fn = jax.jit(jax.vmap(lambda f: spatial.apply(f, p_spatial)))
    configs = {
        "SVGF": SequenceConfig(SVGFConfig()),
        "SVGF, max history (before fix)": SequenceConfig(SVGFConfig(
            reproject=ReprojectConfig(history="max"))),
    }
    with Progress(len(configs) + 3, "filtering", quiet=quiet, delay=0.0) as bar:
        t = time.perf_counter()
        outs["spatial only (svgf_spatial)"] = np.asarray(fn(frames))
        secs["spatial only (svgf_spatial)"] = time.perf_counter() - t
        bar.update(1)
        for name, cfg in configs.items():
            t = time.perf_counter()
            o = run_sequence(frames, default_params(cfg), cfg)
            outs[name], hist[name] = np.asarray(o["color"]), np.asarray(o["history_len"])
            secs[name] = time.perf_counter() - t
            bar.update(1)
        # TAA as its own scan over SVGF's output: the same as SVGF + TAA in one scan, one
        # compilation less
        taa = SequenceConfig(None, TAAConfig())
        for name, src in (("SVGF + TAA", outs["SVGF"]), ("TAA only", outs["noisy input"])):
            t = time.perf_counter()
            outs[name] = np.asarray(run_sequence(frames._replace(color=jnp.asarray(src)),
                                                 default_params(taa), taa)["color"])
            secs[name] = time.perf_counter() - t + (secs["SVGF"] if name == "SVGF + TAA" else 0)
            bar.update(1)
    return outs, secs, hist


def sequences(scene, args):
    """(noisy frames, reference frames) of one scene."""
    size = (args.size, args.size)
    if scene == "synthetic":
        # peak speeds: disc 3 px/frame, background 0.75 px/frame
        return layered_sequence(args.frames, args.size, args.size, pan=9.0, z_fg=3.0,
                                z_bg=12.0, radius=args.size / 5, noise=0.5, seed=args.seed,
                                period=30.0)
    noisy = render_frames(scene, args.frames, size, args.spp, args.seed, args.cache)
    refs = render_frames(scene, args.frames, size, args.ref_spp, 10_000 + args.seed, args.cache)
    return noisy, refs


NAMES = ["noisy input", "spatial only (svgf_spatial)", "SVGF", "SVGF, max history (before fix)",
         "SVGF + TAA", "TAA only"]
SHORT = dict(zip(NAMES, ["noisy", "spatial", "SVGF", "SVGF max-h", "SVGF+TAA", "TAA"]))


def study_scene(scene, args, report):
    noisy, refs = sequences(scene, args)
    # ages and edges from the references' geometry: their depth and normals average many
    # samples, so edge pixels do not count as new every frame the way noisy AOVs make them
    ages = pixel_ages(refs)
    bands = np.stack([edge_band(f) for f in refs])
    outs, secs, hist = run_methods(noisy)
    ms = {name: measures(o, refs, ages, bands) for name, o in outs.items()}
    steady = slice(min(8, args.frames - 1), None)
    rows = []
    for name in NAMES:
        m = ms[name]
        rows.append({"method": name, "relMSE (all frames)": np.mean(m["per_frame"]),
                     f"relMSE (frames >= {steady.start})": np.mean(m["per_frame"][steady]),
                     "flicker": np.nanmean(m["flicker"]),
                     "edge band relMSE": m["band"],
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
                + ", ".join(f"{k}: {v}" for k, v in counts) + ".")
    h_w, h_m = hist["SVGF"], hist["SVGF, max history (before fix)"]
    differ = np.abs(h_w - h_m) > 0.5
    report.text(
        f"Weighted vs max history: the two runs' history lengths differ (by > 0.5 frame) at "
        f"{100 * differ.mean():.2f}% of the pixel-frames, and at {100 * (differ & (np.minimum(h_w, h_m) < 5)).mean():.2f}% "
        f"one of them is below 5, the only range where the length changes anything: "
        f"alpha = max(0.2, 1/h) is 0.2 from h = 5 on, and the 7x7 variance estimate is used "
        f"below h = 4.")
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

    def err(n):
        return np.mean((outs[n][t_show] - ref) ** 2 / (ref ** 2 + 0.01), -1)

    scale = max(float(np.percentile(err("spatial only (svgf_spatial)"), 99)), 1e-6)
    tiles += [(f"err {SHORT[n]}", to_png8(np.repeat(np.clip(err(n) / scale, 0, 1)[..., None], 3, -1)))
              for n in NAMES]
    tiles += [("new (age 1)", to_png8(np.repeat((ages[t_show] == 1)[..., None] * 1.0, 3, -1)))]
    path = report.out / f"{stem}_frames.png"
    write_png(path, compose(tiles, columns=7))
    report.image(path, f"{scene}, frame {t_show}: outputs, relMSE maps (one scale), new pixels")
    return rows


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell", "thin", "synthetic"],
                   help="tracer scenes and/or 'synthetic' (default %(default)s)")
    p.add_argument("--frames", type=int, default=30, help="sequence length (default %(default)s)")
    p.add_argument("--size", type=int, default=48, help="image side in pixels (default %(default)s)")
    p.add_argument("--spp", type=int, default=2, help="samples per pixel of the noisy frames")
    p.add_argument("--ref-spp", type=int, default=256, help="samples per pixel of the references")
    p.add_argument("--seed", type=int, default=100, help="seed of frame 0 (frame f: seed + f)")
    args = p.parse_args(argv)
    if args.quick:
        args.frames, args.size, args.ref_spp = 6, 16, 16
    report = Report("temporal" if not args.quick else "temporal_quick", args.out,
                    {"scenes": " ".join(args.scenes), "frames": args.frames,
                     "size": f"{args.size}x{args.size}", "spp": args.spp,
                     "ref_spp": args.ref_spp, "seed": args.seed},
                    title="Temporal filtering: spatial-only vs SVGF vs SVGF + TAA")
    report.text(
        "All errors are relMSE = mean((x - r)^2 / (r^2 + 0.01)) against the per-frame "
        "reference. *flicker*: relMSE of the frame-to-frame difference, i.e. of "
        "x_t - x_{t-1} + r_{t-1} against r_t (0 for an output that changes exactly as the "
        "reference does, whatever the camera motion). *edge band*: pixels within 1 px of an "
        "object-id change (moving silhouettes: ghosting). *age a-b*: pixels whose surface has "
        "been visible for a..b frames (strict reprojection of the reference geometry; frame 0 "
        "excluded), so `age 1-1` is the first frame after a disocclusion (lag). seconds: wall "
        "time including compilation (the compiled functions are reused across scenes).",
        "SVGF and TAA use their defaults (alpha 0.2, 5 a-trous levels, level-0 feedback, "
        "history cap 32, object-id stops; TAA alpha 0.1, variance clipping gamma 1, blending "
        "on Reinhard-weighted colour, no sharpening). The spatial-only row is the registry's "
        "`svgf_spatial` method with the tracer's per-pixel variance. Every method filters the "
        "combined colour (the direct/indirect split is dropped).",
        "The tracer jitters every sample uniformly inside its pixel (box filter) rather than "
        "shifting the camera by a sub-pixel sequence, so each frame is already anti-aliased "
        "on average: TAA here works as a temporal stabiliser and accumulator, not as an "
        "anti-aliasing filter. Frame f uses seed `seed + f`: with one seed for all frames "
        "every pixel would repeat its random numbers and the noise would not average out.")
    summary = {}
    for scene in args.scenes:
        summary[scene] = study_scene(scene, args, report)
    print(report.write())
    for scene, rows in summary.items():
        for r in rows:
            print(scene, {k: (round(float(v), 5) if isinstance(v, (float, np.floating)) else v)
                          for k, v in r.items()})


if __name__ == "__main__":
    sys.exit(main())
