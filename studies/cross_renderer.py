"""Cross-renderer validation: our methods and Open Image Denoise on Mitsuba 3 and Cycles files.

    nice -n 10 python -m studies.cross_renderer --render [--size 192] [--ref-spp 4096]
    nice -n 10 python -m studies.cross_renderer [--size 192] [--ref-spp 4096]

``--render`` makes the set in ``out/cross_renderer/`` (not committed) from nothing: the scenes of
``studies.xr_scenes`` rendered by ``studies.render_mitsuba`` and ``studies.render_cycles`` (each
in its own process) at ``--spp`` (default 1, 4, 16; ``--seeds`` noisy renders each, seeds 0, 1,
...: at small sizes a file's relMSE rests on a few bright pixels and moves several-fold from one
seed to the next, so ratios are taken of errors averaged over the seeds) and two references of
``--ref-spp / 2`` samples each (seeds 1001 and 1002); files already there are kept. Without
``--render`` the set is scored (missing files are an error): every registered method the file's
buffers allow, OIDN colour only and OIDN with albedo + normal, each on every noisy file, against
the mean of the two references. Columns: relMSE, PSNR of the tonemapped images, mean LDR-FLIP
of the tonemapped images (when ``flip-evaluator`` is installed), denoise time (median of
``--repeats`` runs, compile time apart). ``ref_floor`` is the reference's own relMSE, estimated
as relMSE(ref_a, ref_b) / 4 (the mean of two references has half the variance of one, and
relMSE(a, b) counts the variance of both): errors near it cannot be ranked. Writes
``cross_renderer.md``, ``.csv`` and ``cross_renderer.png`` (images of a few files) and prints,
per file, our default method's and our best method's relMSE over OIDN+aux's and the default's
over the best classical filter's.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from studies import common, xr_scenes

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "out" / "cross_renderer"
RENDERERS = {"mitsuba": "studies.render_mitsuba", "cycles": "studies.render_cycles"}
REF_SEEDS = (1001, 1002)


def noisy_path(cache, renderer, scene, size, spp, seed=0) -> Path:
    """Seed 0 is ``<scene>_<size>px_<spp>spp.exr`` (the name ``kpcn.data.folder_pairs`` reads);
    other seeds add ``_s<seed>``."""
    tail = "" if seed == 0 else f"_s{seed}"
    return Path(cache) / renderer / f"{scene}_{size}px_{spp}spp{tail}.exr"


def reference_paths(cache, renderer, scene, size, ref_spp) -> list[Path]:
    return [Path(cache) / renderer / f"{scene}_{size}px_ref{ref_spp // 2}spp_s{s}.exr"
            for s in REF_SEEDS]


def render_jobs(cache, scenes, size, spps, ref_spp, renderers=tuple(RENDERERS),
                seeds=1) -> list[tuple]:
    """(renderer, scene, path, spp, seed, is_reference) of every file of the set."""
    jobs = []
    for renderer in renderers:
        for scene in scenes:
            for spp in spps:
                for seed in range(seeds):
                    jobs.append((renderer, scene,
                                 noisy_path(cache, renderer, scene, size, spp, seed), spp, seed,
                                 False))
            for path, seed in zip(reference_paths(cache, renderer, scene, size, ref_spp),
                                  REF_SEEDS):
                jobs.append((renderer, scene, path, ref_spp // 2, seed, True))
    return jobs


def render_set(cache, scenes, size, spps, ref_spp, renderers=tuple(RENDERERS),
               seeds=1) -> float:
    """Render the missing files of the set (each render in a fresh renderer process, its
    wall time recorded in ``render_times*.json``); returns the seconds spent."""
    import json
    import os
    import time

    from jaxdenoise.progress import Progress

    assets = Path(cache) / "assets"
    xr_scenes.write_assets(assets)
    todo = [j for j in render_jobs(cache, scenes, size, spps, ref_spp, renderers, seeds)
            if not j[2].is_file()]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    # one log per renderer list, so that drivers of different renderers can run at once
    log = Path(cache) / ("render_times.json" if set(renderers) == set(RENDERERS)
                         else f"render_times_{'_'.join(renderers)}.json")
    times = json.loads(log.read_text()) if log.is_file() else {}
    start = time.perf_counter()
    with Progress(sum(j[3] for j in todo) or 1, "render (samples per pixel)", delay=0) as bar:
        for renderer, scene, path, spp, seed, is_ref in todo:
            t = time.perf_counter()
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name("partial_" + path.name)
            cmd = [sys.executable, "-m", RENDERERS[renderer], scene, str(tmp), "--spp", str(spp),
                   "--size", str(size), "--seed", str(seed), "--assets", str(assets)]
            if is_ref and renderer == "mitsuba":
                cmd.append("--reference")
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0 or not tmp.is_file():
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
            tmp.rename(path)
            times[f"{renderer}/{path.name}"] = time.perf_counter() - t
            log.write_text(json.dumps(times, indent=1))
            bar.update(spp, file=path.name)
    return time.perf_counter() - start


# -- the one place that calls our denoisers ------------------------------------------------------

def ours(frame) -> tuple[str, dict]:
    """(name of the default method for ``frame``, {name: jitted fn(frame) -> (H, W, 3)} of every
    method of the registry that ``frame``'s buffers allow, each given the buffers it needs and
    the file lacks as ``jaxdenoise denoise`` gives them: estimated, ``api.complete``)."""
    import functools

    from jaxdenoise import registry

    ok, _ = registry.available(frame)
    run = common.denoise_color()
    return registry.choose(frame)[0], {n: functools.partial(_call, run, registry.load(n))
                                       for n in ok}


def _call(run, denoiser, frame):
    from jaxdenoise import api

    return run(denoiser, api.complete(frame, denoiser)[0])


LEARNED = ("kpcn", "mlp")  # our other methods are the classical filters


def flip(x, ref) -> float:
    """Mean LDR-FLIP of the tonemapped images (nan when flip-evaluator is not installed)."""
    try:
        import flip_evaluator
    except ImportError:
        return float("nan")
    from jaxdenoise.tonemap import tonemap
    t, r = (np.array(tonemap(a), np.float32, order="C") for a in (x, ref))  # writable copies
    return float(flip_evaluator.evaluate(r, t, "LDR")[1])


def score(a):
    import jax

    from jaxdenoise import metrics
    from jaxdenoise.progress import Progress
    from jaxdenoise.readers import read_frame
    from studies import peers

    files = [(r, s, spp, seed) for r in RENDERERS for s in a.scenes for spp in a.spp
             for seed in range(a.seeds)]
    missing = [str(noisy_path(a.set, *f[:2], a.size, *f[2:])) for f in files
               if not noisy_path(a.set, *f[:2], a.size, *f[2:]).is_file()]
    missing += [str(p) for r in RENDERERS for s in a.scenes
                for p in reference_paths(a.set, r, s, a.size, a.ref_spp) if not p.is_file()]
    if missing:
        raise SystemExit(f"{len(missing)} file(s) of the set missing (first: {missing[0]}); "
                         f"make them with --render and the same --size/--spp/--ref-spp/--seeds")
    rep = common.Report("cross_renderer", a.out,
                        {"scenes": " ".join(a.scenes), "size": f"{a.size}x{a.size}",
                         "spp": a.spp, "noisy seeds": a.seeds,
                         "reference spp": f"{a.ref_spp} (2 seeds)",
                         "repeats": a.repeats},
                        title="Cross-renderer validation: Mitsuba 3 and Cycles files")
    from jaxdenoise.variance import estimate_variance
    from jaxdenoise.xla import jit

    estimate = jit(estimate_variance)
    rows, compiled, shown, var_rows = [], {}, {}, []
    refs = {}
    with Progress(len(files), "score") as bar:
        for renderer, scene, spp, seed in files:
            if (renderer, scene) not in refs:
                ra, rb = (read_frame(p).frame.color for p in
                          reference_paths(a.set, renderer, scene, a.size, a.ref_spp))
                refs[renderer, scene] = ((ra + rb) / 2, float(metrics.relmse(ra, rb)) / 4)
            ref, floor = refs[renderer, scene]
            frame = read_frame(noisy_path(a.set, renderer, scene, a.size, spp, seed)).frame
            default, fns = ours(frame)
            # the methods that use a variance, run again on the estimated one
            estimated = frame._replace(variance=estimate(frame))
            var_users = ours(estimated)[1].keys() - ours(frame._replace(variance=None))[1].keys()
            if frame.variance is not None and spp > 1 and seed == 0:
                var_rows.append(variance_row(renderer, scene, spp, frame, estimated))
            entries = [("-", "noisy", lambda: np.asarray(frame.color), False, frame)]
            entries += [("ours", n, fn, True, frame) for n, fn in fns.items()]
            entries += [("oidn", n, peers.runner(n, frame), False, frame)
                        for n in ("oidn", "oidn_aux")]
            entries += [("est_var", n + " (estimated variance)", fn, True, estimated)
                        for n, fn in ours(estimated)[1].items() if n in var_users]
            if frame.variance is not None and default not in var_users:
                # the default estimates a missing variance itself (api.complete), as on Cycles
                entries.append(("est_var", default + " (estimated variance)", fns[default], True,
                                frame._replace(variance=None)))
            for who, name, fn, is_jax, fr in entries:
                fj = jax.device_put(fr)
                key = (name, fr.present(), fr.shape)
                repeats = a.repeats if seed == 0 else 1  # times are taken on seed 0
                if is_jax:
                    t = common.time_call(compiled.get(key, (fn,))[0], fj, repeats=repeats,
                                         warmup=0 if key in compiled else 1)
                    compile_s = compiled.setdefault(key, (t["compiled"], t["compile_s"]))[1]
                else:
                    t, compile_s = common.time_call(fn, repeats=repeats), 0.0
                out = np.asarray(t["result"], np.float32)
                rows.append({"renderer": renderer, "scene": scene, "spp": spp, "seed": seed,
                             "who": who,
                             "method": name + (" (default)" if name == default else ""),
                             "relmse": float(metrics.relmse(out, ref)),
                             "psnr_db": float(metrics.psnr(out, ref)), "flip": flip(out, ref),
                             "time_ms": 1e3 * t["median_s"], "compile_s": compile_s,
                             "ref_floor": floor})
                if spp == sorted(a.spp)[len(a.spp) // 2] and seed == 0:
                    shown[renderer, scene, name] = out
            shown[renderer, scene, "reference"] = ref
            bar.update(1, file=f"{renderer}/{scene}/{spp}/s{seed}")
    for vr in var_rows:  # the relMSE of each variance user with the true and the estimated one
        for r in rows:
            if (r["renderer"], r["scene"], r["spp"], r["seed"]) == (
                    vr["renderer"], vr["scene"], vr["spp"], 0):
                base = r["method"].split()[0]
                if r["who"] == "est_var":
                    vr[f"{base} est"] = r["relmse"]
                elif any(x["method"].startswith(base + " (estimated") for x in rows):
                    vr[f"{base} true"] = r["relmse"]
    ratios = ratio_rows(rows)
    rep.text(*set_description(a, refs))
    rep.text("Each noisy file is denoised by every method its buffers allow and by OIDN; the "
             "methods that use a variance run once more on the variance "
             "`jaxdenoise.variance.estimate_variance` makes from the image (rows `est_var`, the "
             "only runs of the MLP and SVGF on Cycles files, which carry no variance; they are "
             "left out of the ratios below); on files with a variance the default method runs "
             "once more without it, estimating it as `jaxdenoise denoise` does (`api.complete`). "
             "Errors are against "
             "the mean of two references of different seeds. `ref_floor` is that reference's own "
             "relMSE (relMSE between the two references / 4): a method's relMSE includes about "
             "this much of the reference's noise, so ratios of errors near it are pulled "
             "towards 1. Times: median of the runs after warm-up on a shared machine (ratios "
             "within one run only).",
             "## Ratios per file\n\nEach relMSE is the mean over the noisy seeds of the file. "
             "`default/oidn_aux`: our default method's relMSE over OIDN "
             "with albedo and normal; `best/oidn_aux`: our best method on that file (picked "
             "afterwards); `default/best_classical`: the default over the best classical filter; "
             "`(-floor)`: the same ratio with the reference floor taken off both errors (nan where "
             "an error is not above the floor); `lowest seed`, `highest seed`: the range of "
             "`default/oidn_aux` over single seeds.")
    rep.table(ratios, list(ratios[0]), stem="cross_renderer_ratios")
    rep.text("## Variance estimated from the image",
             "`jaxdenoise.variance.estimate_variance` (SVGF's spatial luminance moments, "
             "edge-stopping on normal, depth and albedo) against the sample variance Mitsuba's "
             "files carry (the pixels where it is > 0): the median and the mean of the "
             "estimate over the true value, the Pearson correlation of their logarithms, and "
             "the relMSE of the methods that use a variance with the true and the estimated one. "
             "On Cycles files the rows `... (estimated variance)` of the big table are the only "
             "runs of those methods.")
    if var_rows:
        rep.table(var_rows, list(var_rows[0]), stem="cross_renderer_variance")
    rep.text("## Every method on every file",
             "relMSE, PSNR and FLIP are means over the noisy seeds (`seeds`), times those of "
             "seed 0; every seed's own row is in `cross_renderer_seeds.csv`.")
    columns = ["renderer", "scene", "spp", "who", "method", "relmse", "psnr_db", "flip",
               "time_ms", "compile_s", "ref_floor"]
    rep.table(seed_means(rows), columns + ["seeds"])
    common.write_table(rows, columns[:3] + ["seed"] + columns[3:],
                       a.out / "cross_renderer_seeds.csv")
    png = picture(shown, a.out / "cross_renderer.png", ratios, sorted(a.spp)[len(a.spp) // 2])
    rep.image(png, "noisy, default, best of ours, OIDN+aux, reference")
    rep.write()
    for r in ratios:
        print(f"{r['renderer']:>8} {r['scene']:<9} {r['spp']:>3} spp: default {r['default']:<6} "
              f"/ OIDN+aux {r['default/oidn_aux']:.2f}x; best {r['best']:<16} "
              f"{r['best/oidn_aux']:.2f}x; default / {r['best_classical']} "
              f"{r['default/best_classical']:.2f}x; default / OIDN+aux on one seed "
              f"{r['default/oidn_aux lowest seed']:.2f}x to "
              f"{r['default/oidn_aux highest seed']:.2f}x")
    return rows


def set_description(a, refs) -> list[str]:
    """The set's section: scenes, files, render time (when recorded), reference floors."""
    import json

    times = {}
    for log in sorted(Path(a.set).glob("render_times*.json")):
        times.update(json.loads(log.read_text()))
    names = [f"{r}/{p.name}" for r, s, p, *_ in render_jobs(a.set, a.scenes, a.size, a.spp,
                                                               a.ref_spp, seeds=a.seeds)]
    took = (f"{sum(times[n] for n in names):.0f} s of wall time on this machine "
            f"(`--render`, every render a process of its own)"
            if all(n in times for n in names) else "(render time not recorded)")
    scenes = [{"scene": n, "description": xr_scenes.scene(n).description,
               **{f"ref_floor {r}": refs[r, n][1] for r in RENDERERS}} for n in a.scenes]
    return ["## The set",
            f"Scenes of `studies/xr_scenes.py`, each rendered by Mitsuba 3 "
            f"(`studies/render_mitsuba.py`) and Cycles (`studies/render_cycles.py`) at "
            f"{a.size}x{a.size}, {', '.join(map(str, a.spp))} spp ({a.seeds} seed(s) each, "
            f"0 to {a.seeds - 1}) and two references of "
            f"{a.ref_spp // 2} spp (seeds {REF_SEEDS[0]}, {REF_SEEDS[1]}), box pixel filter; "
            f"rendered in {took}.", common.markdown_table(scenes, list(scenes[0]))]


def variance_row(renderer, scene, spp, frame, estimated) -> dict:
    """How the estimated variance compares with the file's own, over pixels where it is > 0."""
    true, est = np.asarray(frame.variance)[..., 0], np.asarray(estimated.variance)[..., 0]
    ok = (true > 0) & (est > 0)
    ratio = est[ok] / true[ok]
    return {"renderer": renderer, "scene": scene, "spp": spp,
            "median est/true": float(np.median(ratio)),
            "mean est / mean true": float(est.mean() / true.mean()),
            "log correlation": float(np.corrcoef(np.log(est[ok]), np.log(true[ok]))[0, 1])}


def seed_means(rows) -> list[dict]:
    """One row per (file, method): relMSE, PSNR and FLIP averaged over the noisy seeds, times
    and reference floor from seed 0, and how many seeds were scored."""
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["renderer"], r["scene"], r["spp"], r["who"], r["method"]),
                          []).append(r)
    out = []
    for group in groups.values():
        first = min(group, key=lambda r: r.get("seed", 0))
        mean = {k: float(np.mean([r[k] for r in group])) for k in ("relmse", "psnr_db", "flip")
                if k in first}
        out.append({**first, **mean, "seeds": len(group)})
    return out


def ratio_rows(rows) -> list[dict]:
    """Per file: OIDN+aux's relMSE, our default and best methods' and the best classical
    filter's (each the mean over the noisy seeds), their ratios (raw and with the reference
    floor taken off), and the lowest and highest ratio of the default to OIDN+aux on one seed."""
    out = []
    means = seed_means(rows)
    for key in dict.fromkeys((r["renderer"], r["scene"], r["spp"]) for r in means):
        sub = [r for r in means if (r["renderer"], r["scene"], r["spp"]) == key]
        oidn = next(r for r in sub if r["method"] == "oidn_aux")
        mine = [r for r in sub if r["who"] == "ours"]
        default = next(r for r in mine if r["method"].endswith("(default)"))
        best = min(mine, key=lambda r: r["relmse"])
        classical = min((r for r in mine if r["method"].split()[0] not in LEARNED),
                        key=lambda r: r["relmse"])
        fl = oidn["ref_floor"]

        def ratio(x, y, floor=0.0):
            """x's relMSE over y's, less ``floor`` (nan where an error is not above it)."""
            if min(x["relmse"], y["relmse"]) <= floor:
                return float("nan")
            return (x["relmse"] - floor) / (y["relmse"] - floor)
        per_seed = {}
        for r in rows:
            if (r["renderer"], r["scene"], r["spp"]) == key and r["method"] in (
                    default["method"], "oidn_aux"):
                per_seed.setdefault(r.get("seed", 0), {})[r["method"]] = r["relmse"]
        seed_ratios = [v[default["method"]] / v["oidn_aux"] for v in per_seed.values()
                       if len(v) == 2]
        out.append({"renderer": key[0], "scene": key[1], "spp": key[2],
                    "oidn_aux": oidn["relmse"], "ref_floor": fl,
                    "default": default["method"].split()[0], "default_relmse": default["relmse"],
                    "best": best["method"].split()[0], "best_relmse": best["relmse"],
                    "best_classical": classical["method"].split()[0],
                    "default/oidn_aux": ratio(default, oidn),
                    "best/oidn_aux": ratio(best, oidn),
                    "default/best_classical": ratio(default, classical),
                    "default/oidn_aux (-floor)": ratio(default, oidn, fl),
                    "best/oidn_aux (-floor)": ratio(best, oidn, fl),
                    "default/oidn_aux lowest seed": min(seed_ratios),
                    "default/oidn_aux highest seed": max(seed_ratios)})
    return out


def picture(shown, path, ratios, spp):
    """A grid, one row per (renderer, scene) at ``spp``: noisy, default, best of ours,
    OIDN+aux, reference (tonemapped)."""
    from jaxdenoise.tonemap import tonemap

    picks = [r for r in ratios if r["spp"] == spp]
    fig, axes = common.figure(len(picks), 5, figsize=(10, 2.1 * len(picks)), squeeze=False)
    for row, r in zip(axes, picks):
        cols = [("noisy", "noisy"), (r["default"], f"default {r['default']}"),
                (r["best"], f"best {r['best']}"), ("oidn_aux", "OIDN+aux"),
                ("reference", "reference")]
        for ax, (name, label) in zip(row, cols):
            ax.imshow(np.asarray(tonemap(shown[r["renderer"], r["scene"], name])),
                      interpolation="nearest")
            ax.set_title(f"{r['renderer']} {r['scene']}: {label}", fontsize=7)
            ax.axis("off")
    return common.save_figure(fig, path)


def main(argv=None):
    p = common.parser(__doc__)
    p.add_argument("--render", action="store_true", help="make the set (missing files only)")
    p.add_argument("--scenes", nargs="+", default=list(xr_scenes.SCENES),
                   help="scene names (default: the set; proc<N>: training scenes, "
                        "studies.xr_procedural)")
    p.add_argument("--renderers", nargs="+", choices=list(RENDERERS), default=list(RENDERERS))
    p.add_argument("--size", type=int, default=192, help="image side (default %(default)s)")
    p.add_argument("--spp", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--ref-spp", type=int, default=4096,
                   help="reference samples per pixel, split over two seeds (default %(default)s)")
    p.add_argument("--set", type=Path, default=CACHE, help="render folder (default %(default)s)")
    p.add_argument("--seeds", type=int, default=3,
                   help="noisy renders per file and spp, seeds 0 to N-1 (default %(default)s)")
    a = p.parse_args(argv)
    if a.quick:
        a.scenes, a.size, a.spp, a.ref_spp, a.repeats, a.seeds = a.scenes[:1], 16, [2], 16, 1, 2
    if a.render:
        seconds = render_set(a.set, a.scenes, a.size, a.spp, a.ref_spp, a.renderers, a.seeds)
        print(f"rendered in {seconds:.0f} s into {a.set}")
        return None
    return score(a)


if __name__ == "__main__":
    main()
