"""Fitting filter parameters: solver cost at 256x256, held-out relMSE of default vs fitted vs
the ideal linear filter at 4 spp, and what model selection keeps per scene.

Parts (``--parts``): ``timing`` (every solver on global joint-bilateral and a-trous parameters,
one 256x256 4-spp cornell frame, reference 256 spp), ``quality`` (cornell, whiteroom, thin at
128x128: train seed 11, held-out seed 12, reference 1024 spp; the ideal linear filter solved on
8 other seeds), ``selection`` (a-trous guides and parameterisations on the central 64x64 crop).
"""

from __future__ import annotations

import numpy as np

from jaxdenoise import fit as F
from jaxdenoise.ideal import apply_linear, ideal_linear_filter
from jaxdenoise.methods import get_method

from .common import Report, parser, render_cached

SCENES = ("cornell", "whiteroom", "thin")


def _relmse(x, ref):
    return float(np.mean((np.asarray(x) - ref) ** 2 / (ref ** 2 + 0.01)))


def timing(rep, size, ref_spp, max_steps, cache, solvers=tuple(F.SOLVERS)):
    train, _ = render_cached("cornell", spp=4, size=size, seed=0, cache=cache)
    held, _ = render_cached("cornell", spp=4, size=size, seed=1, cache=cache)
    ref, secs = render_cached("cornell", spp=ref_spp, size=size, seed=1000, cache=cache)
    rows = []
    for method in ("joint_bilateral", "atrous"):
        for solver in solvers:
            r = F.fit(method, [train], [ref.color], solver=solver, max_steps=max_steps,
                      held_out=([held], [ref.color])).report
            rows.append(dict(method=method, solver=f"{solver} ({r['solver']})",
                             params=r["n_params"], iterations=r["iterations"],
                             time_s=r["time_s"], cpu_s=r["cpu_s"],
                             after_first_s=r["time_s"] - r["first_step_s"],
                             first_step_s=r["first_step_s"],
                             step_s=r["step_s"], stop=r["message"], train=r["train_loss"],
                             held_out_default=r["held_out_initial_loss"],
                             held_out_fitted=r["held_out_loss"]))
            print(rows[-1], flush=True)
    rep.text(f"## Solver cost: global parameters, one {size[1]}x{size[0]} frame, 4 spp",
             f"Cornell, train seed 0, held-out seed 1, reference {ref_spp} spp (render "
             f"{secs:.0f} s). relMSE. time_s is the whole solve; first_step_s is the first "
             "iteration, which compiles the solver's step and, on the first use of each "
             "derivative kind, the filter; after_first_s the solve without that first "
             "iteration; step_s the median later iteration; cpu_s the CPU time of all threads "
             "(on a loaded shared machine a better measure of the 2-core cost than wall time). "
             "The target is under 60 s.")
    rep.table(rows, stem="fitting_timing")


def _crop(frame, c):
    if c is None:
        return frame
    h, w = frame.shape
    y, x = (h - c) // 2, (w - c) // 2
    return frame._replace(**{k: v[y:y + c, x:x + c] for k, v in frame._asdict().items()
                             if v is not None})


def _data(scene, size, cache, crop=None):
    train = _crop(render_cached(scene, spp=4, size=size, seed=11, cache=cache)[0], crop)
    held = _crop(render_cached(scene, spp=4, size=size, seed=12, cache=cache)[0], crop)
    ref = _crop(render_cached(scene, spp=1024, size=size, seed=1000, cache=cache)[0], crop)
    return train, held, ref.color


def quality(rep, size, cache, max_steps, n_ideal):
    rows = []
    for scene in SCENES:
        train, held, ref = _data(scene, size, cache)
        row = dict(scene=scene, noisy=_relmse(held.color, ref))
        for method, kind in (("joint_bilateral", "global"), ("atrous", "per_level")):
            m = get_method(method)
            row[f"{method} default"] = F.evaluate(m, m.default_params(), [held], [ref])
            r = F.fit(m, [train], [ref], parameterisation=kind, max_steps=max_steps,
                      held_out=([held], [ref]))
            row[f"{method} fitted ({kind})"] = r.report["held_out_loss"]
        seeds = [render_cached(scene, spp=4, size=size, seed=100 + i, cache=cache)[0].color
                 for i in range(n_ideal)]
        for radius in (2, 5):
            ideal = ideal_linear_filter(np.stack(seeds), ref, radius=radius, ridge=1e-3)
            row[f"ideal r={radius} in-sample"] = _relmse(ideal.filtered, ref[None])
            row[f"ideal r={radius} held-out"] = _relmse(
                apply_linear(held.color, ideal.weights, radius), ref)
        rows.append(row)
        print(row, flush=True)
    rep.text(f"## Held-out relMSE at 4 spp, {size[1]}x{size[0]}",
             "Train seed 11, held-out seed 12, reference 1024 spp; lbfgs, relMSE loss. The ideal "
             f"linear filter (per-pixel ridge least squares, ridge 1e-3) is solved on {n_ideal} "
             "other 4-spp seeds against the reference: 'in-sample' is its error on those seeds "
             "(the lower bound of any linear filter of that support, r=5 being joint bilateral's "
             "11x11), 'held-out' its weights applied to seed 12.")
    rep.table(rows, stem="fitting_quality")


def selection(rep, size, cache, crop, max_steps):
    for scene in SCENES:
        train, held, ref = _data(scene, size, cache, crop)
        sel = F.select_model("atrous", [train], [ref], [held], [ref],
                             kinds=("global", "per_level", "tiles"), max_steps=max_steps)
        k = sel.kept
        rep.text(f"## Model selection, atrous, {scene} (central {crop}x{crop})",
                 f"Kept: guides {', '.join(k['guides']) or '(none)'}, {k['kind']}, "
                 f"{k['n_params']} parameters, held-out relMSE {k['held_out_loss']:.5g} "
                 f"(tolerance {sel.tol:.0%} of the best).", sel.table())
        print(scene, k["guides"], k["kind"], k["n_params"], flush=True)


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--parts", nargs="+", default=["timing", "quality", "selection"])
    p.add_argument("--max-steps", type=int, default=50)
    p.add_argument("--timing-size", type=int, default=256, help="timing frame size (square)")
    p.add_argument("--solvers", nargs="+", default=list(F.SOLVERS), help="solvers timed")
    a = p.parse_args(argv)
    big, small, crop = ((64, 64), (32, 32), 16) if a.quick else ((256, 256), (128, 128), 64)
    big = big if a.quick else (a.timing_size, a.timing_size)
    rep = Report("fitting", a.out, dict(parts=a.parts, max_steps=a.max_steps, quick=a.quick,
                                        timing_size=big[0], solvers=a.solvers),
                 title="Fitting filter parameters (jaxopt, optimistix) and the ideal linear filter")
    if "timing" in a.parts:
        timing(rep, big, 16 if a.quick else 256, a.max_steps, a.cache, tuple(a.solvers))
    if "quality" in a.parts:
        quality(rep, small, a.cache, a.max_steps, 4 if a.quick else 8)
    if "selection" in a.parts:
        selection(rep, small, a.cache, crop, a.max_steps)
    print(f"wrote {rep.write()}")


if __name__ == "__main__":
    main()
