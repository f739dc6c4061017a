"""The speed-versus-accuracy frontier: render time + denoise time against relMSE, every method,
every sample count, and the equal-time question.

    nice -n 15 python -m studies.frontier [--size 128] [--scenes cornell whiteroom thin]
                                          [--spp 1 2 4 8 16 32 64] [--ref-check SEED]
                                          [--name frontier_512] [--from-csv] [--quick]

For each scene and spp the tracer renders one noisy frame (seed 0, cached under studies/cache/)
and every method denoises it: none, gaussian, bilateral, joint bilateral at radii 2, 3 and 5,
a-trous at 1 to 5 levels, SVGF's spatial filter, the fitted a-trous (``jaxdenoise.fit``, LM on
independent seeds), the MLP and KPCN when their models ship, OIDN and OpenCV's joint
bilateral when the ``peers`` extra is installed. Denoise time is the median of ``--repeats`` runs after a warm-up,
compile time apart (paid once per image size, listed in its own table); render time is the
tracer's wall time for that frame. relMSE is against a ``--ref-spp`` render (seed 1000; one
value, or one per scene), whose own error is reported as a floor (``reference_floor``).
Results are written after each scene, so an interrupted run leaves the scenes it finished.

Plots: time against relMSE per scene with the Pareto front (``frontier_SCENE.png``, and all
scenes in ``frontier.png``). Equal time: for budgets equal to the time of an unfiltered render
of N spp, the configuration (spp, method) of least relMSE whose render + denoise time fits.
"""

from __future__ import annotations

import copy
import sys

import jax.numpy as jnp
import numpy as np

from jaxdenoise.denoiser import Denoised, Denoiser
from studies import common
from studies import peers as P

SPP = (1, 2, 4, 8, 16, 32, 64)
SCENES = ("cornell", "whiteroom", "thin")


class Unfiltered(Denoiser):
    """The noisy colour as it is: the "none" row, timed like the others."""

    def __call__(self, frame) -> Denoised:
        return Denoised(jnp.asarray(frame.color))


def _variants():
    """name -> (family, denoiser): our methods and their radius / level variants, all
    ``jaxdenoise.classical`` denoisers (``Unfiltered`` for "none") or the shipped models (the
    MLP and KPCN, the default method)."""
    from jaxdenoise import registry
    from jaxdenoise.classical import ATrous, Bilateral, Gaussian, JointBilateral, SVGFSpatial

    out = {"none": ("none", Unfiltered())}
    for n, cls in (("gaussian", Gaussian), ("bilateral", Bilateral)):
        out[n] = (n, cls())
    for r in (2, 3, 5):
        out[f"jbf_r{r}"] = ("joint_bilateral", JointBilateral(radius=r))
    for lv in range(1, 6):
        out[f"atrous_L{lv}"] = ("atrous", ATrous(levels=lv))
    out["svgf_spatial"] = ("svgf_spatial", SVGFSpatial())
    for name in ("mlp", "kpcn"):
        try:
            if name in registry.names():
                out[name] = (name, registry.load(name))
        except Exception as e:  # an optional model that fails to load is reported, not fatal
            print(f"{name} unavailable: {e}")
    return out


def fit_atrous(scenes, size, spp, *, ref_spp, steps, cache, seeds=(11,)):
    """Global a-trous parameters fitted with jaxopt LM (``jaxdenoise.fit``) on noisy renders of
    independent seeds (not the evaluated seed 0) against the references, at ``size`` (global
    parameters do not depend on the image size); ``ref_spp``: scene -> reference spp.
    Returns (the fitted ATrous denoiser, report)."""
    from jaxdenoise.fit import fit

    frames, refs = [], []
    for s in scenes:
        ref, _ = common.render_cached(s, spp=ref_spp[s], size=size, seed=1000, cache=cache)
        for seed in seeds:
            frames.append(common.render_cached(s, spp=spp, size=size, seed=seed, cache=cache)[0])
            refs.append(ref.color)
    res = fit("atrous", frames, refs, solver="lm", max_steps=steps)
    return res.denoiser, res.report


def run(scenes, size, spps, *, repeats, ref_spp, cache, fit_steps, fit_spp, fit_size,
        methods=None, quiet=False, on_scene=None):
    """All measurements: (rows, compile rows, fit report or None); ``ref_spp``: scene ->
    reference spp; ``methods``: names to keep (default all); ``on_scene(rows, compile_rows,
    fit_report, scenes_done)`` after each scene (to write partial results of a long run)."""
    import jax

    from jaxdenoise import metrics
    from jaxdenoise.progress import Progress

    hw = (size, size)
    variants = {n: v for n, v in _variants().items() if methods is None or n in methods}
    fit_report = None
    if fit_steps > 0:
        fitted, fit_report = fit_atrous(scenes, (fit_size, fit_size), fit_spp, ref_spp=ref_spp,
                                        steps=fit_steps,
                                        cache=cache)
        variants["fitted_atrous"] = ("fitted", fitted)
    jitted = common.denoise_color()  # the denoiser an argument: compiled once per variant
    compiled, compile_rows, rows = {}, [], []
    peer_names = [n for n in P.available() if n in ("oidn", "oidn_aux", "opencv_jbf")
                  and (methods is None or n in methods)]
    jobs = [(s, spp) for s in scenes for spp in spps]
    with Progress(len(jobs), "frontier", quiet=quiet) as bar:
        for scene, spp in jobs:
            ref = np.asarray(common.render_cached(scene, spp=ref_spp[scene], size=hw, seed=1000,
                                                  cache=cache)[0].color)
            frame, render_s = common.render_cached(scene, spp=spp, size=hw, seed=0, cache=cache)
            fj = jax.device_put(frame)
            for name, (family, d) in variants.items():
                if name not in compiled:
                    t = common.time_call(jitted, d, fj, repeats=repeats)
                    compiled[name] = t["compiled"]
                    compile_rows.append({"method": name, "compile_s": t["compile_s"]})
                else:
                    t = common.time_call(compiled[name], d, fj, repeats=repeats, warmup=0)
                rows.append(_row(scene, spp, name, family, render_s, t, ref, metrics))
            for name in peer_names:
                t = common.time_call(P.runner(name, frame), repeats=repeats)
                rows.append(_row(scene, spp, name, "peer", render_s, t, ref, metrics))
            bar.update(1)
            if on_scene and spp == spps[-1]:
                on_scene(rows, compile_rows, fit_report, scenes[:scenes.index(scene) + 1])
    return rows, compile_rows, fit_report


def _row(scene, spp, name, family, render_s, t, ref, metrics):
    out = np.asarray(t["result"], np.float32)
    return {"scene": scene, "spp": spp, "method": name, "family": family,
            "render_s": render_s, "denoise_s": t["median_s"],
            "total_s": render_s + t["median_s"], "relmse": float(metrics.relmse(out, ref)),
            "psnr_db": float(metrics.psnr(out, ref))}


def render_model(spp, seconds):
    """(a, b) of seconds ~ a + b spp by least squares in relative error, a >= 0."""
    A = np.stack([np.ones_like(spp), spp], 1) / seconds[:, None]
    a, b = np.linalg.lstsq(A, np.ones_like(spp), rcond=None)[0]
    if a < 0:  # through the origin: b minimises sum (b spp / t - 1)^2
        x = spp / seconds
        a, b = 0.0, float(x.sum() / (x * x).sum())
    return float(a), float(b)


def smooth_times(rows):
    """Replace load noise by models of the costs, in place; the measured times stay in
    ``render_s`` and ``denoise_s``.

    Render time is linear in spp, so ``render_model_s`` = a + b spp, fitted per scene over its
    measured renders in relative error (each render weighs the same, so that the long 64 spp
    render does not decide the 1 spp time alone) with a >= 0 (a negative intercept would make
    the 1 and 2 spp renders free). A filter's cost does not depend on spp or on the image
    content, so ``denoise_model_s`` is the median of the method's denoise times over every
    scene and spp of the run (the image size is one). ``total_s`` is the sum of the two
    models."""
    for scene in {r["scene"] for r in rows}:
        pts = {r["spp"]: r["render_s"] for r in rows if r["scene"] == scene}
        a, b = render_model(np.array(sorted(pts), float), np.array([pts[k] for k in sorted(pts)]))
        for r in rows:
            if r["scene"] == scene:
                r["render_model_s"] = float(max(a + b * r["spp"], 1e-6))
    for m in {r["method"] for r in rows}:
        med = float(np.median([r["denoise_s"] for r in rows if r["method"] == m]))
        for r in rows:
            if r["method"] == m:
                r["denoise_model_s"] = med
    for r in rows:
        r["total_s"] = r["render_model_s"] + r["denoise_model_s"]
    return rows


def equal_time(rows, scene):
    """For budgets = the time of an unfiltered render of N spp: the best (spp, method)."""
    sub = [r for r in rows if r["scene"] == scene]
    out = []
    for b in (r for r in sub if r["method"] == "none"):
        fits = [r for r in sub if r["total_s"] <= b["total_s"] * 1.0000001]
        best = min(fits, key=lambda r: r["relmse"])
        out.append({"scene": scene, "budget_s": b["total_s"], "budget": f"{b['spp']} spp render",
                    "unfiltered_relmse": b["relmse"], "best_spp": best["spp"],
                    "best_method": best["method"], "best_relmse": best["relmse"],
                    "gain": b["relmse"] / best["relmse"]})
    return out


def reference_floor(rows, scenes, size, *, ref_spp, cache, check_seed=None):
    """How much of a relMSE is the reference's own noise, per scene.

    Two estimates. From the unfiltered render of S spp (the run's highest): with unbiased
    samples the squared error adds, relMSE(none@S) ~ v/S + v/ref_spp, so the reference's part
    is relMSE(none@S) * S / (S + ref_spp) (``ref_spp``: scene -> spp). With ``check_seed``: a
    second reference (that seed) against the first, whose relMSE is about twice one
    reference's error, so half of it."""
    from jaxdenoise import metrics
    out = []
    for scene in scenes:
        none = max((r for r in rows if r["scene"] == scene and r["method"] == "none"),
                   key=lambda r: r["spp"])
        n = ref_spp[scene]
        row = {"scene": scene, "ref_spp": n, "none_spp": none["spp"],
               "none_relmse": none["relmse"],
               "floor_from_none": none["relmse"] * none["spp"] / (none["spp"] + n)}
        if check_seed is not None:
            a = common.render_cached(scene, spp=n, size=size, seed=1000, cache=cache)[0]
            b = common.render_cached(scene, spp=n, size=size, seed=check_seed,
                                     cache=cache)[0]
            row["two_refs_relmse"] = float(metrics.relmse(np.asarray(b.color),
                                                          np.asarray(a.color)))
            row["floor_two_refs"] = row["two_refs_relmse"] / 2
        out.append(row)
    return out


FAMILY_STYLE = {"none": ("k", "o"), "gaussian": ("tab:gray", "v"), "bilateral": ("tab:brown", "^"),
                "joint_bilateral": ("tab:blue", "s"), "atrous": ("tab:green", "D"),
                "svgf_spatial": ("tab:red", "P"), "fitted": ("tab:purple", "*"),
                "mlp": ("tab:pink", "X"), "kpcn": ("tab:olive", "p"),
                "peer": ("tab:orange", "h")}


def plot(rows, scene, ax):
    sub = [r for r in rows if r["scene"] == scene]
    for fam, (col, mk) in FAMILY_STYLE.items():
        pts = [r for r in sub if r["family"] == fam]
        if pts:
            ax.scatter([r["total_s"] for r in pts], [r["relmse"] for r in pts], c=col, marker=mk,
                       s=22, label=fam, alpha=0.8)
    front = [sub[i] for i in common.pareto([(r["total_s"], r["relmse"]) for r in sub])]
    ax.step([r["total_s"] for r in front], [r["relmse"] for r in front], "k-", where="post",
            lw=1, alpha=0.6, label="Pareto front")
    for r in front:
        ax.annotate(f"{r['method']}@{r['spp']}", (r["total_s"], r["relmse"]), fontsize=6,
                    xytext=(3, 3), textcoords="offset points")
    ax.set(xscale="log", yscale="log", xlabel="render + denoise time (s)", ylabel="relMSE",
           title=scene)
    ax.grid(True, which="both", alpha=0.3)
    return front


COLUMNS = ["scene", "spp", "method", "family", "render_s", "denoise_s", "render_model_s",
           "denoise_model_s", "total_s", "relmse", "psnr_db"]


def _load(out, name="frontier"):
    import csv
    with open(out / f"{name}.csv") as fh:
        rows = [{k: (v if k in ("scene", "method", "family") else
                     int(v) if k == "spp" else float(v)) for k, v in r.items()}
                for r in csv.DictReader(fh)]
    with open(out / f"{name}_compile.csv") as fh:
        compile_rows = [{"method": r["method"], "compile_s": float(r["compile_s"])}
                        for r in csv.DictReader(fh)]
    old = (out / f"{name}.md").read_text() if (out / f"{name}.md").exists() else ""
    fit_line = next((ln for ln in old.splitlines() if ln.startswith("Fitted a-trous:")), "")
    return rows, compile_rows, fit_line


def report(rep, rows, compile_rows, fit_line, scenes, out, *, name="frontier", floor=None):
    """Plots and tables of the measurements ``rows`` (after ``smooth_times``); ``floor``: the
    rows of ``reference_floor``."""
    fig, axes = common.figure(1, len(scenes), figsize=(5.2 * len(scenes), 4.4), squeeze=False)
    fronts = {}
    for ax, s in zip(axes[0], scenes):
        fronts[s] = plot(rows, s, ax)
        f1, ax1 = common.figure(figsize=(6, 4.6))
        plot(rows, s, ax1)
        ax1.legend(fontsize=7)
        common.save_figure(f1, out / f"{name}_{s}.png")
    axes[0][0].legend(fontsize=7)
    common.save_figure(fig, out / f"{name}.png")
    rep.text("Times: the cores are shared with other work, so single timings are noisy. The "
             "plots and tables use models of the two costs (`smooth_times`): render time = "
             "a + b spp fitted per scene over its measured renders (relative least squares, "
             "a >= 0), denoise time = the "
             "method's median over every scene and spp of the run (a filter's cost does not "
             "depend on either). The raw times are in the CSV (`render_s`, `denoise_s`).")
    rep.image(out / f"{name}.png", "time against relMSE, Pareto front")
    if floor:
        rep.text("## The reference's own error",
                 "relMSE is measured against a finite-spp reference, so every relMSE carries "
                 "the reference's error too: `floor_*` estimates that part (see "
                 "`reference_floor`). Differences between configurations smaller than the "
                 "floor are not resolved by this run.")
        rep.table(floor, list(floor[0].keys()), stem=f"{name}_reference_floor")
    rep.text("## Pareto fronts", "Configurations not beaten in both time and relMSE by another.")
    rep.table([dict(r) for s in scenes for r in fronts[s]],
              ["scene", "spp", "method", "render_model_s", "denoise_model_s", "total_s",
               "relmse"], stem=f"{name}_pareto")
    rep.text("## Equal time", "Budget = the time of an unfiltered render of N spp; best = the "
             "(spp, method) of least relMSE within that budget; gain = unfiltered relMSE / best.")
    rep.table([r for s in scenes for r in equal_time(rows, s)],
              ["scene", "budget", "budget_s", "unfiltered_relmse", "best_spp", "best_method",
               "best_relmse", "gain"], stem=f"{name}_equal_time")
    rep.text("## Compile time (once per image size)")
    rep.table(compile_rows, ["method", "compile_s"], stem=f"{name}_compile")
    if fit_line:
        rep.text(fit_line)
    rep.text("## All measurements")
    rep.table(rows, COLUMNS)


def main(argv=None):
    p = common.parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=list(SCENES))
    p.add_argument("--size", type=int, default=128, help="image side (default %(default)s; "
                   "256 and 512 have 4x and 16x its pixels)")
    p.add_argument("--spp", type=int, nargs="+", default=list(SPP))
    p.add_argument("--ref-spp", type=int, nargs="+", default=[1024], help="reference spp: one "
                   "value, or one per scene (default %(default)s)")
    p.add_argument("--fit-steps", type=int, default=10, help="LM steps of the fitted a-trous "
                   "(0: no fitted row)")
    p.add_argument("--fit-spp", type=int, default=4)
    p.add_argument("--fit-size", type=int, default=64, help="image side of the fit's renders")
    p.add_argument("--methods", nargs="+", default=None, help="only these methods (default: all)")
    p.add_argument("--from-csv", action="store_true", help="measure nothing: rebuild the report "
                   "and plots from OUT/frontier.csv and frontier_compile.csv of an earlier run")
    p.add_argument("--ref-check", type=int, default=None, metavar="SEED",
                   help="also render a second reference with this seed and report the relMSE "
                        "between the two references (the reference floor)")
    p.add_argument("--name", default="frontier", help="stem of the result files (default "
                   "%(default)s; e.g. frontier_512 so that a second size keeps the first)")
    a = p.parse_args(argv)
    if a.quick:
        a.scenes, a.size, a.spp, a.ref_spp, a.repeats, a.fit_steps = \
            ["cornell"], 16, [1, 4], [16], 1, 0
    if len(a.ref_spp) not in (1, len(a.scenes)):
        p.error(f"--ref-spp: one value or one per scene ({len(a.scenes)}), got {a.ref_spp}")
    ref_spp = dict(zip(a.scenes, a.ref_spp * len(a.scenes) if len(a.ref_spp) == 1
                       else a.ref_spp))
    args = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(["python -m studies.frontier", *args])
    rep = common.Report(a.name, a.out, command=command, config={
        "scenes": " ".join(a.scenes), "size": f"{a.size}x{a.size}", "spp": a.spp,
        "reference spp": " ".join(f"{s} {n}" for s, n in ref_spp.items()),
        "timed runs": a.repeats,
        "fitted": f"a-trous, jaxopt LM, {a.fit_steps} steps, {a.fit_spp} spp, "
                  f"{a.fit_size}x{a.fit_size}, seed 11"},
        title="Speed against accuracy: the frontier")
    if a.size < 256 and not a.quick:
        rep.text(f"**Reduced configuration.** The issue asks for 256x256 and 512x512; this run "
                 f"is {a.size}x{a.size} so that it finishes in minutes on 2 shared cores. "
                 f"Denoise time scales with the pixel count; `--size 256` / `--size 512` run the "
                 f"full sizes.")
    if a.from_csv:
        rows, compile_rows, fit_line = _load(a.out, a.name)
        old = (a.out / f"{a.name}.md").read_text().splitlines()
        keep = ("- machine:", "- versions:", "- date:", "Command:")
        for i, part in enumerate(rep.parts):
            for ln in old:
                if part.startswith(keep) and ln.startswith(part.split(":")[0] + ":"):
                    rep.parts[i] = ln
        rep.text("(Tables and plots rebuilt with `--from-csv` from the measurements of the run "
                 "named above, the machine and date being those of that run.)")
    hw = (a.size, a.size)

    def write(rows, compile_rows, fit_line, scenes, partial=False):
        r = copy.copy(rep)
        r.parts = list(rep.parts)
        if partial:
            r.text(f"**Partial results** (the run goes on): scenes done so far: "
                   f"{' '.join(scenes)}.")
        floor = reference_floor(rows, scenes, hw, ref_spp=ref_spp, cache=a.cache,
                                check_seed=a.ref_check)
        report(r, smooth_times(rows), compile_rows, fit_line, scenes, a.out, name=a.name,
               floor=floor)
        return r.write()

    def fit_text(fit_report):
        return "" if not fit_report else (
            f"Fitted a-trous: {fit_report['iterations']} LM iterations, train loss "
            f"{fit_report['initial_loss']:.4g} -> {fit_report['train_loss']:.4g}, "
            f"{fit_report['time_s']:.1f} s.")

    if a.from_csv:
        scenes = [s for s in a.scenes if any(r["scene"] == s for r in rows)]
    else:
        def on_scene(rows, compile_rows, fit_report, done):
            if len(done) < len(a.scenes):
                write(rows, compile_rows, fit_text(fit_report), done, partial=True)

        rows, compile_rows, fit_report = run(a.scenes, a.size, a.spp, repeats=a.repeats,
                                             ref_spp=ref_spp, cache=a.cache,
                                             fit_steps=a.fit_steps, fit_spp=a.fit_spp,
                                             fit_size=a.fit_size, methods=a.methods,
                                             on_scene=on_scene)
        fit_line, scenes = fit_text(fit_report), a.scenes
    print(write(rows, compile_rows, fit_line, scenes).read_text())
    return rows


if __name__ == "__main__":
    main()
