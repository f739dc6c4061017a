"""Feature ablation: which guides matter, per scene, as held-out relMSE per added feature.

    nice -n 15 python -m studies.ablation [--scenes cornell whiteroom thin] [--size 64]

One filter, the edge-avoiding a-trous (``jaxdenoise.filters.atrous``, ``--levels`` levels,
global parameters shared by the levels), with guides added one at a time:

    colour only -> + normal -> + depth -> + albedo demodulation -> + variance
    -> + object id -> + roughness

("+ variance" replaces the colour distance by Rousselle et al. 2012's variance-normalised one,
the ``color_var`` factor.) Direct and indirect light are not split (one image filtered), so
that only the listed guides change. For every scene and configuration the free parameters are
fitted (``jaxdenoise.fit``, jaxopt Levenberg-Marquardt, relMSE) on ``--spp`` renders of
training seeds 21 and 22 and scored on seed 0 (held out). The gain column is the held-out
relMSE of the previous row over this row's: above 1, the feature helped.

The relMSE of these filters is not convex in their parameters: from a start on a plateau
Levenberg-Marquardt may not move at all. Each fit therefore starts from the best (by training
loss) of a few candidates (``starts``): the start values scaled by 0.1 to 10 together, and the
previous configuration's fitted values for the parameters it shares. The table shows the
training loss at that start and after the fit, so that a row whose solver did not move is
visible (``moved`` = the fitted parameters differ from the start by more than 1%).

Each fit runs to a plateau (``fit_to_plateau``): Levenberg-Marquardt in chunks of ``--chunk``
iterations, each chunk starting from the last one's parameters, until a chunk lowers the
training loss by less than ``--rtol`` (relative), jaxopt's own gradient criterion is met, or
``--steps`` iterations are spent. ``last_drop`` is the relative decrease over the last chunk:
how far from converged a fit that hit the cap still was.
"""

from __future__ import annotations

import copy
import os

import numpy as np

from studies import common

STEPS = ("colour", "normal", "depth", "demodulation", "variance", "objectid", "roughness")
START = {"sigma_color": 1.0, "color_k": 1.0, "sigma_n": 32.0, "sigma_depth": 0.05,
         "sigma_roughness": 0.1}


def config(upto: int, levels: int):
    """(apply(frame, params), params0, needs) of the configuration with STEPS[:upto + 1]."""
    from jaxdenoise import filters as F
    from jaxdenoise.pipeline import filter_frame

    on = set(STEPS[:upto + 1])
    factors = ["color_var" if "variance" in on else "color"]
    factors += [f for f in ("normal", "depth", "objectid", "roughness") if f in on]
    names = [n for f in factors for n in F.FACTORS[f].params]
    params0 = {n: START[n] for n in names}
    guides = [g for g in ("normal", "depth", "objectid", "roughness") if g in on]

    def apply(frame, params):
        def filt(x, v, f):
            g = {n: getattr(f, n) for n in guides}
            if "variance" in on:
                return F.atrous(x, g, params, levels=levels, factors=tuple(factors),
                                variance=v)[0]
            return F.atrous(x, g, params, levels=levels, factors=tuple(factors))

        return filter_frame(frame, filt, demod="demodulation" in on, split=False,
                            need_variance="variance" in on).color

    return apply, params0


SCALES = (0.1, 0.3, 1.0, 3.0, 10.0)


def starts(params0: dict, prev: dict | None) -> list[tuple[str, dict]]:
    """(label, start) candidates: ``params0`` scaled by SCALES, and ``params0`` overridden by
    the previous configuration's fitted ``prev`` where the names match."""
    out = [(f"x{s:g}", {k: v * s for k, v in params0.items()}) for s in SCALES]
    shared = {k: float(np.mean(v)) for k, v in (prev or {}).items() if k in params0}
    if shared:
        out.append(("previous fit", {**params0, **shared}))
    return out


def moved(a: dict, b: dict, rtol: float = 0.01) -> bool:
    return any(abs(float(np.mean(b[k])) / float(np.mean(a[k])) - 1) > rtol for k in a)


def fit_to_plateau(apply, frames, refs, start: dict, *, chunk: int, max_steps: int,
                   rtol: float) -> dict:
    """Levenberg-Marquardt (``jaxdenoise.fit``, jaxopt LM) in chunks of ``chunk`` iterations
    from ``start`` until a chunk's relative loss decrease is below ``rtol``, the solver reports
    convergence or ``max_steps`` iterations are done (the damping restarts with each chunk).
    Returns {params, iterations, train_loss, last_drop, plateau, time_s, message}."""
    from jaxdenoise.fit import fit

    params, its, secs, drop, plateau, msg = start, 0, 0.0, float("inf"), False, ""
    while its < max_steps and not plateau:
        res = fit(apply, frames, refs, params0=params, solver="lm",
                  max_steps=min(chunk, max_steps - its))
        r = res.report
        its, secs, params, msg = its + r["iterations"], secs + r["time_s"], res.params, r["message"]
        drop = (r["initial_loss"] - r["train_loss"]) / r["train_loss"]
        plateau = r["converged"] or drop < rtol
    return {"params": params, "iterations": its, "train_loss": r["train_loss"],
            "last_drop": drop, "plateau": plateau, "time_s": secs,
            "message": msg if r["converged"] else
            f"plateau (chunk drop < {rtol:g})" if plateau else "reached --steps"}


def main(argv=None):
    from jaxdenoise.fit import evaluate
    from jaxdenoise.progress import Progress

    p = common.parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell", "whiteroom", "thin"])
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--ref-spp", type=int, default=1024)
    p.add_argument("--levels", type=int, default=4)
    p.add_argument("--steps", type=int, default=80, help="most LM iterations per fit")
    p.add_argument("--chunk", type=int, default=10, help="LM iterations per chunk")
    p.add_argument("--rtol", type=float, default=1e-4, help="plateau: a chunk lowers the "
                   "training loss by less than this (relative)")
    a = p.parse_args(argv)
    if a.quick:
        a.scenes, a.size, a.ref_spp, a.levels, a.steps, a.chunk = ["cornell"], 16, 16, 2, 2, 1
    hw = (a.size, a.size)
    rep = common.Report("ablation", a.out, {
        "scenes": " ".join(a.scenes), "size": f"{a.size}x{a.size}", "spp": a.spp,
        "reference spp": a.ref_spp, "filter": f"a-trous, {a.levels} levels",
        "fit": f"jaxopt LM to a plateau (chunks of {a.chunk}, rtol {a.rtol:g}, at most "
               f"{a.steps} iterations), train seeds 21-22, held-out seed 0",
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", "(none)")},
        title="Feature ablation: which guides matter")
    rep.text(__doc__.split("\n\n", 2)[2].strip())
    steps = STEPS[:2] if a.quick else STEPS
    configs = [config(i, a.levels) for i in range(len(steps))]
    rows = []
    with Progress(len(a.scenes) * len(steps), "ablation") as bar:
        for scene in a.scenes:
            ref = common.render_cached(scene, spp=a.ref_spp, size=hw, seed=1000,
                                       cache=a.cache)[0].color
            train = [common.render_cached(scene, spp=a.spp, size=hw, seed=s, cache=a.cache)[0]
                     for s in (21, 22)]
            test = common.render_cached(scene, spp=a.spp, size=hw, seed=0, cache=a.cache)[0]
            prev, prev_params = None, None
            for step, (apply, params0) in zip(steps, configs):
                cands = [(lab, c, evaluate(apply, c, train, [ref, ref]))
                         for lab, c in starts(params0, prev_params)]
                label, start, start_loss = min(cands, key=lambda c: c[2])
                res = fit_to_plateau(apply, train, [ref, ref], start, chunk=a.chunk,
                                     max_steps=a.steps, rtol=a.rtol)
                held = evaluate(apply, res["params"], [test], [ref])
                prev_params = res["params"]
                rows.append({"scene": scene, "added": step, "n_params": len(params0),
                             "start": label, "start_train_relmse": start_loss,
                             "train_relmse": res["train_loss"],
                             "moved": moved(start, res["params"]),
                             "held_out_relmse": held,
                             "gain": (prev / held) if prev else float("nan"),
                             "fit_s": res["time_s"], "iterations": res["iterations"],
                             "plateau": res["plateau"], "last_drop": res["last_drop"],
                             "message": res["message"],
                             "params": " ".join(f"{k}={float(np.mean(v)):.3g}"
                                                for k, v in res["params"].items())})
                prev = held
                bar.update(1)
            if scene != a.scenes[-1]:  # partial results of a long run
                write(rep, rows, a.scenes[:a.scenes.index(scene) + 1], partial=True)
    path = write(rep, rows, a.scenes)
    print(path.read_text())
    return rows


def write(rep, rows, scenes, partial=False):
    """Summary and table of ``rows`` into a copy of ``rep``; returns the written path."""
    rep = copy.copy(rep)
    rep.parts = list(rep.parts)
    if partial:
        rep.text(f"**Partial results** (the run goes on): scenes done: {' '.join(scenes)}.")
    for scene in scenes:
        sub = [r for r in rows if r["scene"] == scene]
        helped = [r["added"] for r in sub[1:] if r["gain"] > 1.02]
        best = min(sub, key=lambda r: r["held_out_relmse"])
        rep.text(f"- {scene}: best held-out relMSE {best['held_out_relmse']:.4g} with guides "
                 f"up to *{best['added']}*; features that improved it by more than 2%: "
                 f"{', '.join(helped) or 'none'}; fits that did not move from their start: "
                 f"{', '.join(r['added'] for r in sub if not r['moved']) or 'none'}; fits "
                 f"that reached the iteration cap before a plateau: "
                 f"{', '.join(r['added'] for r in sub if not r['plateau']) or 'none'} "
                 f"(largest last-chunk drop {max(r['last_drop'] for r in sub):.2g}).")
    rep.table(rows, ["scene", "added", "n_params", "start", "start_train_relmse",
                     "train_relmse", "moved", "held_out_relmse", "gain", "fit_s", "iterations",
                     "plateau", "last_drop", "message", "params"])
    return rep.write()


if __name__ == "__main__":
    main()
