"""Many-light sampling study: NEE, RIS and ReSTIR DI on the 1,040-light gallery.

``python -m studies.many_lights`` renders direct light only (max_depth 2) on ``manylights``
(still camera) and ``manylights-pan`` (moving camera) and writes studies/results/many_lights.md
and PNGs:

1. MSE against a reference at equal samples (1 sample per pixel per frame) and at equal time
   (each method gets round(T / t) samples or reservoir chains, T = the frame time of unbiased
   ReSTIR with temporal and spatial reuse), for uniform and power light selection (NEE with
   MIS), RIS with M = 1, 4, 16, 32, and ReSTIR DI (temporal, spatial, both; biased and
   unbiased). Temporal methods run ``--frames`` frames; errors are averaged over the last
   ``--eval`` frames.
2. The lecture's claim that k neighbours over n spatial iterations act like k^n M candidates:
   effective candidate counts measured on the unshadowed luminance (V = 1), where the RIS
   error is exactly a / M, so M_eff = a / MSE.
3. ReSTIR + denoiser against NEE + denoiser (relMSE, jaxdenoise's denoisers with
   default parameters).

MSE is over the pixels that see no emitter directly: the lamps themselves are identical in
every method and their anti-aliasing noise (pixel jitter over a lamp edge) is not light
sampling. Times are wall-clock seconds of ``tracer.render`` per frame on this machine (2 shared
cores), medians over the evaluated frames.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import tracer
from jaxdenoise.compose import compose
from jaxdenoise.frame import frame_from_render
from jaxdenoise.io import atomic_write_text, write_png
from jaxdenoise.progress import Progress
from jaxdenoise.tonemap import to_png8
from tracer import many_lights as ml
from tracer import restir as rs
from tracer.light_select import luminance
from tracer.scenes import get_scene

OUT = Path(__file__).parent / "results"
SCENES = ("manylights", "manylights-pan")
EXPOSURE = 0.0

METHODS = [  # name, render options, ReSTIR config (None: no reuse)
    ("uniform", {"lights": "uniform"}, None),
    ("power", {"lights": "power"}, None),
    ("RIS M=1", {"lights": "ris", "ris_m": 1}, None),
    ("RIS M=4", {"lights": "ris", "ris_m": 4}, None),
    ("RIS M=16", {"lights": "ris", "ris_m": 16}, None),
    ("RIS M=32", {"lights": "ris", "ris_m": 32}, None),
    ("ReSTIR biased temporal", {"lights": "restir"}, {"spatial": False}),
    ("ReSTIR biased spatial", {"lights": "restir"}, {"temporal": False}),
    ("ReSTIR biased both", {"lights": "restir"}, {}),
    ("ReSTIR unbiased temporal", {"lights": "restir"}, {"spatial": False, "unbiased": True}),
    ("ReSTIR unbiased spatial", {"lights": "restir"}, {"temporal": False, "unbiased": True}),
    ("ReSTIR unbiased both", {"lights": "restir"}, {"unbiased": True}),
    ("ReSTIR biased both M=4", {"lights": "restir"}, {"M": 4}),
    ("ReSTIR unbiased both M=4", {"lights": "restir"}, {"M": 4, "unbiased": True}),
]
BUDGET = "ReSTIR unbiased both"
# METHODS' ReSTIR runs start from the paper's configuration (Bitterli et al. 2020, Sec. 6),
# not from the equal-time default of ``--lights restir`` (``tracer.many_lights.EQUAL_TIME``)
PAPER = {"M": 32, "spatial": True, "k": 5, "iterations": 2, "unbiased": False}

# the equal-time scan (``--scan``): name, ReSTIR config over PAPER's radius etc.
SCAN = [
    ("paper: M=32 k=5 n=2 unbiased", {**PAPER, "unbiased": True, "radius": 30.0}),
    ("paper: M=32 k=5 n=2 biased", {**PAPER, "radius": 30.0}),
    ("M=8 k=3 n=1 r=10 biased", {"M": 8, "spatial": True, "k": 3, "iterations": 1,
                                 "radius": 10.0, "unbiased": False}),
] + [(f"M={m} k=1 n=1 r=10 {'unbiased' if u else 'biased'}",
      {"M": m, "spatial": True, "k": 1, "iterations": 1, "radius": 10.0, "unbiased": u})
     for m in (4, 8) for u in (True, False)] + [
    (f"M={m} temporal {'unbiased' if u else 'biased'}", {"M": m, "spatial": False, "unbiased": u})
    for m in (4, 8) for u in (True, False)]


class Study:
    def __init__(self, width, height, frames, n_eval, ref_spp, radius):
        self.w, self.h, self.frames, self.n_eval, self.ref_spp = width, height, frames, n_eval, ref_spp
        self.radius = radius
        self._refs, self._masks = {}, {}

    @property
    def eval_frames(self):
        return list(range(self.frames - self.n_eval, self.frames))

    def render(self, scene, frame, spp, opts, state=None):
        return tracer.render(scene, spp=spp, seed=1 + frame, width=self.w, height=self.h,
                             max_depth=2, frame=frame, restir=state, **opts)

    def reference(self, scene, frame):
        key = (scene, get_scene(scene).camera(frame))  # a still camera shares one reference
        if key not in self._refs:
            r = tracer.render(scene, spp=self.ref_spp, seed=10 ** 6 + frame, width=self.w,
                              height=self.h, max_depth=2, frame=frame, lights="power")
            self._refs[key] = r.buffers["color"].astype(np.float64)
        return self._refs[key]

    def mask(self, scene, frame):
        """(H, W) True where no camera ray of the pixel sees an emitter directly."""
        key = (scene, get_scene(scene).camera(frame))
        if key not in self._masks:
            self._masks[key] = ml.emitter_free_mask(get_scene(scene), frame, self.w, self.h)
        return self._masks[key]

    def mse(self, scene, frame, img):
        m = self.mask(scene, frame)
        return float(np.mean((img[m] - self.reference(scene, frame)[m]) ** 2))

    def run(self, scene, opts, cfg, spp):
        """Render a method's sequence: (mean MSE over the eval frames, median s/frame, last
        image, last Render, mean relative bias of the lamp-free image mean)."""
        state = None if cfg is None else ml.new_restir(self.w, self.h, spp, **{
            **PAPER, "radius": self.radius, **cfg})
        temporal = cfg is not None and cfg.get("temporal", True)
        frames = range(self.frames) if temporal else self.eval_frames
        errs, secs, bias, img = [], [], [], None
        for f in frames:
            r = self.render(scene, f, spp, opts, state)
            if f in self.eval_frames:
                img = r.buffers["color"].astype(np.float64)
                errs.append(self.mse(scene, f, img))
                secs.append(r.stats["seconds"])
                m = self.mask(scene, f)
                bias.append(img[m].mean() / self.reference(scene, f)[m].mean() - 1)
        return float(np.mean(errs)), float(np.median(secs)), img, r, float(np.mean(bias))


def sampling_tables(st: Study, scene: str, bar) -> tuple[list, dict]:
    rows, imgs = {}, {}
    for name, opts, cfg in METHODS:
        out = st.run(scene, opts, cfg, 1)
        rows[name] = out[0], out[1], out[4]
        bar.update(1)
    t_budget = rows[BUDGET][1]
    table = []
    for name, opts, cfg in METHODS:
        err1, t1, bias1 = rows[name]
        n = max(1, int(round(t_budget / t1)))
        err_t, t_n, img, _, bias_t = st.run(scene, opts, cfg, n)
        imgs[name] = img
        table.append((name, t1, err1, n, t_n, err_t, bias1, bias_t))
        bar.update(1)
    return table, imgs


def effective_counts(st: Study, seeds=2, m_ref=4096, same_point=False) -> list:
    """M_eff of spatial reuse on the unshadowed luminance of still frame 0.

    ``same_point``: the control case, every pixel shades the same point (the image centre's
    first hit), so all neighbours share one target and only overlap limits M_eff.
    """
    sc = get_scene("manylights")
    n = st.w * st.h
    pix = np.arange(n)
    pts = ml.gbuffer(sc, sc.camera(0), pix, np.zeros(n, np.int64), seed=5, width=st.w,
                           height=st.h)
    if same_point:
        pts = pts.take(np.full(n, (st.h // 2) * st.w + st.w // 2 + st.w * st.h // 4))
    lights = ml.light_set(sc)
    # reference: the mean of m_ref power-sampled candidates; RIS's error is a / M with
    # a = per-pixel variance of one candidate's weight p_hat / p
    reps = 64
    tiled = pts.take(np.tile(pix, reps))
    rng = np.random.default_rng(11)
    acc, acc2 = np.zeros(n), np.zeros(n)
    for _ in range(m_ref // reps):
        w = luminance(rs.nee(tiled, lights, "power", rng, None)).reshape(reps, n)
        acc += w.sum(0)
        acc2 += (w ** 2).sum(0)
    ref = acc / m_ref
    a = float(np.mean(acc2 / m_ref - ref ** 2))  # mean per-pixel variance of one candidate
    mask = pts.valid & (ref > 0)

    def err(est):
        return float(np.mean((est[mask] - ref[mask]) ** 2)) - a / m_ref  # minus the ref's noise

    rows = []
    for m in (32, 128):
        e = np.mean([err(luminance(rs.shade(pts, rs.ris(pts, lights, m, "power",
                                                        np.random.default_rng(s)), lights, None)))
                     for s in range(seeds)])
        rows.append((f"RIS M={m}", m, m, m, a / e))
    for radius in ((st.radius, 30.0) if not same_point else (st.radius,)):
        for k, iters in ((5, 1), (5, 2), (5, 3)):
            cfg = rs.ReSTIRConfig(temporal=False, unbiased=True, k=k, iterations=iters,
                                  radius=radius)
            es, ms = [], []
            for s in range(seeds):
                r = rs.ReSTIR(cfg, (st.h, st.w), 1)
                es.append(err(luminance(r.frame(pts, lights, np.random.default_rng(100 + s),
                                                None))))
                ms.append(np.median(r.prev[0].M))
            rows.append((f"spatial k={k} n={iters} radius {radius:g} px", (k + 1) ** iters * 32,
                         k ** iters * 32, np.mean(ms), a / np.mean(es)))
    return rows


def denoised(st: Study, scene: str, out: Path = OUT) -> tuple[list, dict]:
    """relMSE of NEE (power) and ReSTIR (2 chains) frames through jaxdenoise's denoisers."""
    from jaxdenoise import api, registry
    from jaxdenoise.metrics import relmse

    f = st.eval_frames[-1]
    m = st.mask(scene, f)
    ref = st.reference(scene, f)
    runs = {"power 2 spp": st.run(scene, {"lights": "power"}, None, 2)}
    runs["ReSTIR unbiased 2 chains"] = st.run(scene, {"lights": "restir"}, {"unbiased": True}, 2)
    runs["ReSTIR equal-time default 2 chains"] = st.run(scene, {"lights": "restir"},
                                                         ml.EQUAL_TIME, 2)
    runs["ReSTIR biased 2 chains"] = st.run(scene, {"lights": "restir"}, {}, 2)
    t_nee = runs["power 2 spp"][1] / 2
    n_eq = max(2, int(round(runs["ReSTIR unbiased 2 chains"][1] / t_nee)))
    runs[f"power {n_eq} spp (equal time)"] = st.run(scene, {"lights": "power"}, None, n_eq)
    rows, tiles = [], [(["reference"], to_png8(ref, EXPOSURE))]
    for name, (_, secs, _, r, _) in runs.items():
        fr = frame_from_render(r)
        row = [name, secs, float(relmse(fr.color[m], ref[m]))]
        for meth in ("joint_bilateral", "atrous", "svgf_spatial"):
            img = api.run(registry.load(meth), fr).color
            row.append(float(relmse(img[m], ref[m])))
            if meth == "joint_bilateral":
                tiles.append((_label(name.replace(" (equal time)", "")) + ["+ joint bilateral"],
                              to_png8(img, EXPOSURE)))
        rows.append(row)
    write_png(out / f"many_lights_denoised_{scene}.png", compose(tiles, columns=3))
    return rows, runs


def equal_time_scan(scene: str, width: int, height: int, frames: int, ref_spp: int,
                    configs=SCAN) -> list:
    """ReSTIR DI configurations against power NEE at equal time, as a user renders them.

    ``frames`` frames of ``scene`` at 1 spp, max_depth 2, on one ``tracer.Pipelines`` pool;
    MSE of the last frame over the lamp-free pixels against power NEE at ``ref_spp``; time:
    median s/frame of frames 1.. (frame 0 holds one-off costs). Power NEE at 1 spp is rendered
    frame by frame alternating with every configuration, so that both see the same load (the
    machine is shared: ratios of neighbours only).
    Returns rows (name, cfg, s/frame, MSE, power s/frame, power MSE at 1 spp, n = power spp
    of equal time, power MSE at n spp, MSE ratio at equal time (measured), efficiency ratio
    MSE_p t_p / (MSE t)).
    """
    sc = get_scene(scene)
    last = frames - 1
    ref = tracer.render(sc, spp=ref_spp, seed=10 ** 6, width=width, height=height, max_depth=2,
                        frame=last, lights="power").frame.color.astype(np.float64)
    mask = ml.emitter_free_mask(sc, last, width, height)

    def sequence(pool, runs):
        """Render the runs [(lights, spp, cfg)] frame by frame, interleaved (so that their
        times see the same load): per run (MSE of the last frame, median s/frame of 1..)."""
        states = [None if cfg is None else ml.new_restir(width, height, spp, **cfg)
                  for _, spp, cfg in runs]
        secs = [[] for _ in runs]
        for f in range(frames):
            for i, (lights, spp, _) in enumerate(runs):
                r = tracer.render(sc, spp=spp, seed=1, width=width, height=height,
                                  max_depth=2, frame=f, lights=lights, restir=states[i],
                                  pool=pool)
                secs[i].append(r.stats["seconds"])
                if f == last:
                    img = r.frame.color.astype(np.float64)
                    secs[i].append(float(np.mean((img[mask] - ref[mask]) ** 2)))
        return [(s[-1], float(np.median(s[1:-1]))) for s in secs]

    rows = []
    with tracer.Pipelines(sc, 2) as pool:
        sequence(pool, [("power", 1, None)])  # warm-up
        for name, cfg in configs:
            (err, t), (err_p, t_p) = sequence(pool, [("restir", 1, cfg), ("power", 1, None)])
            n = max(1, int(round(t / t_p)))
            err_n = sequence(pool, [("power", n, None)])[0][0] if n > 1 else err_p
            rows.append((name, cfg, t, err, t_p, err_p, n, err_n, err_n / err,
                         err_p * t_p / (err * t)))
    return rows


def scan_report(rows: list, scene: str, args) -> list[str]:
    md = [f"\n## {scene}: ReSTIR DI configurations at equal time\n",
          f"{args.scan_width}x{args.scan_height}, 1 spp, max_depth 2, {args.scan_frames} frames "
          f"of the camera path, MSE of the last frame over the lamp-free pixels "
          f"(`emitter_free_mask`) against power NEE at {args.scan_ref_spp} spp. Equal time: "
          "power NEE rendered at n = round(t / t_power) spp (measured), and the efficiency "
          "ratio MSE_power(1 spp) t_power / (MSE t).\n",
          "| configuration | s/frame | MSE | power s/frame | power MSE 1 spp | n | "
          "power MSE n spp | equal samples | equal time (n spp) | equal time (efficiency) |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for name, _, t, err, t_p, err_p, n, err_n, ratio, eff in rows:
        md.append(f"| {name} | {t:.3f} | {err:.5f} | {t_p:.3f} | {err_p:.5f} | {n} | "
                  f"{err_n:.5f} | {err_p / err:.1f}x | {ratio:.2f}x | {eff:.2f}x |")
    best = max(rows, key=lambda r: r[9])
    md.append(f"\nBest at equal time ({scene}): {best[0]}, {best[9]:.2f}x (efficiency), "
              f"{best[8]:.2f}x against power NEE rendered at {best[6]} spp.\n")
    return md


def _label(name: str) -> list[str]:
    """Tile label lines short enough for compose's font."""
    return name.replace("ReSTIR ", "ReSTIR|").split("|")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=int, default=96)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--frames", type=int, default=6, help="frames per sequence (default 6)")
    p.add_argument("--eval", type=int, default=3, help="last frames evaluated (default 3)")
    p.add_argument("--ref-spp", type=int, default=1024, help="reference spp (default 1024)")
    p.add_argument("--radius", type=float, default=6.0,
                   help="spatial reuse radius in pixels (default 6: ReSTIR's 30 px is for "
                   "~1080p; at 96x64 it spans a third of the image)")
    p.add_argument("--out", type=Path, default=OUT, help="results folder (default studies/results)")
    p.add_argument("--scan", action="store_true",
                   help="only the equal-time scan of ReSTIR configurations (writes "
                   "many_lights_equal_time.md)")
    p.add_argument("--scan-width", type=int, default=256)
    p.add_argument("--scan-height", type=int, default=192)
    p.add_argument("--scan-frames", type=int, default=8)
    p.add_argument("--scan-ref-spp", type=int, default=512)
    p.add_argument("--quick", action="store_true",
                   help="a tiny smoke run: 24x16, 2 frames, 1 evaluated, 32 reference spp")
    args = p.parse_args(argv)
    if args.quick:
        args.width, args.height, args.frames, args.eval, args.ref_spp, args.radius = \
            24, 16, 2, 1, 32, 3.0
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.scan:
        md = ["# ReSTIR DI at equal time: a scan of configurations\n",
              f"Command: `python -m studies.many_lights --scan --scan-width {args.scan_width} "
              f"--scan-height {args.scan_height} --scan-frames {args.scan_frames} "
              f"--scan-ref-spp {args.scan_ref_spp}`. Times: wall-clock s/frame of "
              "`tracer.render` (2 pipelines) on a 2-core CPU shared with other jobs; each "
              "configuration is rendered frame by frame alternating with power NEE at 1 spp.\n"]
        for scene in SCENES:
            rows = equal_time_scan(scene, args.scan_width, args.scan_height, args.scan_frames,
                                   args.scan_ref_spp)
            md += scan_report(rows, scene, args)
        (out / "many_lights_equal_time.md").write_text("\n".join(md))
        print("\n".join(md))
        return 0
    st = Study(args.width, args.height, args.frames, args.eval, args.ref_spp, args.radius)
    t0 = time.perf_counter()
    md = [f"# Many-light sampling: NEE, RIS, ReSTIR DI\n",
          f"Command: `python -m studies.many_lights --width {args.width} --height {args.height} "
          f"--frames {args.frames} --eval {args.eval} --ref-spp {args.ref_spp} "
          f"--radius {args.radius:g}`. ReSTIR: M = 32, k = 5, n = 2, temporal M clamp 20x, "
          f"spatial radius {args.radius:g} px. Direct light "
          f"only (max_depth 2), {args.width}x{args.height}; reference: power NEE at "
          f"{args.ref_spp} spp per evaluated frame. MSE over pixels that see no emitter "
          f"directly, averaged over frames {st.eval_frames}. Times: s/frame (median) of "
          f"`tracer.render` on a shared 2-core CPU.\n"]
    tables = {}
    with Progress(2 * 2 * len(METHODS), "many-light study", quiet=False) as bar:
        for scene in SCENES:
            tables[scene] = sampling_tables(st, scene, bar)
    for scene in SCENES:
        table, imgs = tables[scene]
        tb = next(r for r in table if r[0] == BUDGET)
        nee = next(r for r in table if r[0] == "power")
        md += [f"\n## {scene}: MSE at equal samples and at equal time\n",
               f"Equal time: every method gets round(T / t) samples (chains for ReSTIR), "
               f"T = {tb[1]:.3f} s/frame of {BUDGET}.\n",
               "Bias: relative error of the lamp-free image mean against the reference "
               "(noise for the unbiased methods, at the level of the MSE's square root over "
               "the image; the biased forms' systematic darkening shows at equal time).\n",
               "| method | s/frame (1 spp) | MSE at 1 spp | equal-time spp | s/frame | "
               "MSE at equal time | MSE / ReSTIR unbiased both (equal time) | bias 1 spp | "
               "bias equal time |",
               "|---|---|---|---|---|---|---|---|---|"]
        for name, t1, e1, n, tn, et, b1, bt in table:
            md.append(f"| {name} | {t1:.3f} | {e1:.4g} | {n} | {tn:.3f} | {et:.4g} | "
                      f"{et / tb[5]:.2f} | {b1:+.3f} | {bt:+.3f} |")
        best = min((r for r in table if r[0].startswith("ReSTIR")), key=lambda r: r[5])
        md.append(f"\nHeadline ({scene}): power NEE / ReSTIR unbiased both MSE = "
                  f"{nee[2] / tb[2]:.1f}x at equal samples, {nee[5] / tb[5]:.2f}x at equal time; "
                  f"best ReSTIR variant at equal time: {best[0]}, power NEE / it = "
                  f"{nee[5] / best[5]:.2f}x.\n")
        tiles = [(["reference"], to_png8(st.reference(scene, st.eval_frames[-1]), EXPOSURE))]
        for name in ("uniform", "power", "RIS M=32", "ReSTIR unbiased temporal",
                     "ReSTIR biased both", "ReSTIR unbiased both"):
            tiles.append((_label(name) + ["equal time"], to_png8(imgs[name], EXPOSURE)))
        png = out / f"many_lights_{scene}.png"
        write_png(png, compose(tiles, columns=3))
        md.append(f"![{scene}]({png.name})\n")

    md += ["\n## Effective candidate counts of spatial reuse (k^n M claim)\n",
           "Unshadowed luminance (V = 1) at the still camera's frame 0, 1 chain, unbiased reuse, "
           "M = 32 initial candidates. For RIS the error is a / M exactly (a: variance of one "
           "candidate's weight, measured), so M_eff = a / MSE; the reference's own noise "
           "a / 4096 is subtracted.\n",
           "| estimator | nominal (k+1)^n M | k^n M | median M after reuse | measured M_eff |",
           "|---|---|---|---|---|"]
    for name, nom, knm, mm, meff in effective_counts(st):
        md.append(f"| {name} | {nom} | {knm} | {mm:.0f} | {meff:.0f} |")
    md += ["\nControl: every pixel shades the same point (one shared target):\n",
           "| estimator | nominal (k+1)^n M | k^n M | median M after reuse | measured M_eff |",
           "|---|---|---|---|---|"]
    for name, nom, knm, mm, meff in effective_counts(st, same_point=True):
        md.append(f"| {name} | {nom} | {knm} | {mm:.0f} | {meff:.0f} |")

    md += ["\n## ReSTIR + denoiser vs NEE + denoiser (relMSE)\n",
           "Last evaluated frame, default parameters of each registered method; variance from "
           "the 2 samples / chains per pixel.\n"]
    for scene in SCENES:
        rows, runs = denoised(st, scene, out)
        md += [f"\n### {scene}\n", "| input | s/frame | noisy | joint_bilateral | atrous | svgf_spatial |",
               "|---|---|---|---|---|---|"]
        for row in rows:
            md.append(f"| {row[0]} | {row[1]:.3f} | " + " | ".join(f"{v:.4g}" for v in row[2:]) + " |")
        eq, ub = rows[-1], rows[1]
        for col, meth in ((3, "joint_bilateral"), (4, "atrous"), (5, "svgf_spatial")):
            md.append(f"- {meth}: relMSE power NEE + filter / ReSTIR unbiased + filter = "
                      f"{rows[0][col] / ub[col]:.1f}x at equal samples, "
                      f"{eq[col] / ub[col]:.2f}x at equal time.")
        md.append(f"\n![denoised {scene}](many_lights_denoised_{scene}.png)\n")
    md.append(f"\nTotal study time {time.perf_counter() - t0:.0f} s.\n")
    atomic_write_text(out / "many_lights.md", "\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
