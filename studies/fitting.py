"""Fitting filter parameters: solver cost at 256x256, held-out relMSE of default vs fitted vs
the ideal linear filter at 4 spp, and what model selection keeps per scene.

Parts (``--parts``): ``jacobian`` (what one least-squares step pays for its Jacobian, forward
mode against the earlier transposed reverse pass, next to one gradient), ``timing`` (every
solver on global joint-bilateral and a-trous parameters, one 256x256 4-spp cornell frame,
reference 256 spp), ``quality`` (cornell, whiteroom, thin at
128x128: train seed 11, held-out seed 12, reference 1024 spp; global, per-level, tile and
per-pixel fits, global fits on the *other* scenes (held-out scene), the shipped MLP, and the
ideal linear filter solved on 8 other seeds: a trivial bound, see ``studies.fitting_ideal`` for
enough seeds), ``selection`` (a-trous guides and
parameterisations on 64x64 renders, every built-in scene).
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import fit as F
from jaxdenoise import registry
from jaxdenoise.classical import NAMED
from jaxdenoise.ideal import apply_linear, ideal_linear_filter
from jaxdenoise.xla import jit

from .common import Report, parser, render_cached, time_call

SCENES = ("cornell", "whiteroom", "thin")
SELECTION_SCENES = ("cornell", "whiteroom", "thin", "manylights", "manylights-pan")


def _relmse(x, ref):
    return float(np.mean((np.asarray(x) - ref) ** 2 / (ref ** 2 + 0.01)))


def _transposed_jacobian(fn):
    """J of fn(z, data) as the fit built it before: J v is the VJP of u -> J^T u at v (two
    reverse passes per tangent through the filters' custom VJP). Kept here as the baseline."""
    def jac(z, data):
        y, vjp_fn = jax.vjp(lambda z: fn(z, data), z)
        transpose = jax.vjp(lambda u: vjp_fn(u)[0], jnp.zeros_like(y))[1]
        return jax.vmap(lambda e: transpose(e)[0], out_axes=1)(jnp.eye(z.size))
    return jit(jac)


def jacobian_cost(rep, train, ref, repeats):
    """What one least-squares step pays for its Jacobian, against one gradient (one BFGS step's
    main cost), per method: the residual, its gradient, J by forward mode through the filters'
    primal code (what fit uses) and J by transposing the reverse pass (the earlier way)."""
    from jaxdenoise.fit import core
    rows = []
    for method in ("joint_bilateral", "atrous"):
        name, apply, start, _ = core.resolve(method)
        frames, refs = core.stack([train], [ref])
        param = core.pz.make("global", start, frames.shape)
        prob = core.Problem(apply, param, "relmse")
        z, data = param.init(start), (frames, refs, {}, jnp.int32(0))
        pieces = (("residual", prob._res), ("value and gradient", prob._vg),
                  ("Jacobian, forward mode (fit)", prob.residual_and_jacobian()),
                  ("Jacobian, transposed reverse (before)", _transposed_jacobian(prob._residual)))
        out = {}
        for label, fn in pieces:
            t = time_call(fn, z, data, repeats=repeats)
            out[label] = t["result"]
            rows.append(dict(method=method, params=param.size, piece=label,
                             compile_s=t["compile_s"], median_s=t["median_s"]))
            print(rows[-1], flush=True)
        j_fwd = out["Jacobian, forward mode (fit)"][1]
        j_rev = out["Jacobian, transposed reverse (before)"]
        rows[-1]["max_rel_diff"] = float(jnp.abs(j_fwd - j_rev).max() / jnp.abs(j_rev).max())
    rep.text("## What a least-squares step pays for its Jacobian",
             "One frame as below, global parameters, relMSE residuals; median of "
             f"{repeats} runs after a warm-up, compilation apart. max_rel_diff: the two "
             "Jacobians' largest difference relative to the largest entry.")
    rep.table(rows, ["method", "params", "piece", "compile_s", "median_s", "max_rel_diff"],
              stem=f"{rep.name}_jacobian")


def _timing_data(size, ref_spp, cache):
    """(train seed 0, held-out seed 1, reference, its render seconds): 4-spp cornell frames."""
    train, _ = render_cached("cornell", spp=4, size=size, seed=0, cache=cache)
    held, _ = render_cached("cornell", spp=4, size=size, seed=1, cache=cache)
    ref, secs = render_cached("cornell", spp=ref_spp, size=size, seed=1000, cache=cache)
    return train, held, ref, secs


def timing(rep, size, ref_spp, max_steps, cache, solvers=tuple(F.SOLVERS)):
    train, held, ref, secs = _timing_data(size, ref_spp, cache)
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
    rep.table(rows, stem=f"{rep.name}_timing")


def _data(scene, size, cache):
    """(train frame seed 11, held-out frame seed 12, reference colour) at 4 spp."""
    train = render_cached(scene, spp=4, size=size, seed=11, cache=cache)[0]
    held = render_cached(scene, spp=4, size=size, seed=12, cache=cache)[0]
    ref = render_cached(scene, spp=1024, size=size, seed=1000, cache=cache)[0]
    return train, held, ref.color


def quality(rep, size, cache, max_steps, n_ideal):
    """One row per (scene, filter, parameterisation, training data): held-out relMSE at 4 spp."""
    data = {scene: _data(scene, size, cache) for scene in SCENES}
    rows = []

    def row(scene, filt, kind, trained_on, n_params, loss):
        rows.append(dict(scene=scene, filter=filt, parameterisation=kind, trained_on=trained_on,
                         params=n_params, held_out_relmse=loss))
        print(rows[-1], flush=True)

    mlp = registry.load("mlp")
    for scene in SCENES:
        train, held, ref = data[scene]
        others = [s for s in SCENES if s != scene]
        row(scene, "noisy", "-", "-", 0, _relmse(held.color, ref))
        for method, kinds in (("joint_bilateral", ("global", "tiles", "pixel")),
                              ("atrous", ("per_level", "tiles"))):
            m = NAMED[method]()
            row(scene, method, "default", "-", 0, F.evaluate(m, None, [held], [ref]))
            for kind in kinds:
                r = F.fit(m, [train], [ref], parameterisation=kind, max_steps=max_steps,
                          held_out=([held], [ref])).report
                row(scene, method, kind, f"{scene} seed 11", r["n_params"], r["held_out_loss"])
            kind = kinds[0]  # the held-out scene: fitted on the other scenes only
            r = F.fit(m, [data[s][0] for s in others], [data[s][2] for s in others],
                      parameterisation=kind, max_steps=max_steps, held_out=([held], [ref])).report
            row(scene, method, kind, " + ".join(others), r["n_params"], r["held_out_loss"])
        trained = ", ".join(_mlp_scenes())
        row(scene, "mlp (shipped)", "per pixel, predicted", trained,
            sum(int(np.size(w)) for w in mlp.weights.values()),
            _relmse(mlp(held).color, ref))
        seeds = [render_cached(scene, spp=4, size=size, seed=100 + i, cache=cache)[0].color
                 for i in range(n_ideal)]
        for radius in (2, 5):
            ideal = ideal_linear_filter(np.stack(seeds), ref, radius=radius, ridge=1e-3)
            n = int(np.size(ideal.weights))
            row(scene, f"ideal linear r={radius}", "per pixel weights", "in-sample", n,
                _relmse(ideal.filtered, ref[None]))
            row(scene, f"ideal linear r={radius}", "per pixel weights",
                f"{scene} {n_ideal} other seeds", n,
                _relmse(apply_linear(held.color, ideal.weights, radius), ref))
    rep.text(f"## Held-out relMSE at 4 spp, {size[1]}x{size[0]}",
             "Train seed 11, held-out seed 12, reference 1024 spp; lbfgs, relMSE loss, "
             f"{max_steps} steps at most. 'trained_on' names the fit's data: the scene's own "
             "seed 11, or the other two scenes (the held-out-scene rows). 'tiles' is a 4x4 grid "
             "per parameter, 'pixel' a map per parameter with the smoothness penalty (1e-2), "
             "both fitted on seed 11 and scored on seed 12 of the same view. The MLP is the "
             "shipped model (trained on 64x64 renders of the scenes it names and procedural "
             "scenes); 'params' counts its weights. The ideal linear filter (per-pixel ridge "
             f"least squares, ridge 1e-3) is solved on {n_ideal} other 4-spp seeds against the "
             "reference: 'in-sample' is its error on those seeds (the lower bound of any linear "
             "filter of that support, r=5 being joint bilateral's 11x11), the other row its "
             "weights applied to seed 12.")
    rep.table(rows, stem=f"{rep.name}_quality")


def _mlp_scenes():
    meta = registry.load_file(registry.shipped_path("mlp"))[1]
    extra = [f"procedural {meta['procedural']}"] if meta.get("procedural") else []
    return list(meta.get("scenes", [])) + extra


def selection(rep, cache, side, max_steps):
    kept = []
    for scene in SELECTION_SCENES:
        train, held, ref = _data(scene, (side, side), cache)
        sel = F.select_model("atrous", [train], [ref], [held], [ref],
                             kinds=("global", "per_level", "tiles"), max_steps=max_steps)
        k = sel.kept
        rep.text(f"## Model selection, atrous, {scene} ({side}x{side})",
                 f"Kept: guides {', '.join(k['guides']) or '(none)'}, {k['kind']}, "
                 f"{k['n_params']} parameters, held-out relMSE {k['held_out_loss']:.5g} "
                 f"(tolerance {sel.tol:.0%} of the best).", sel.table())
        print(scene, k["guides"], k["kind"], k["n_params"], flush=True)
        best = min(c["held_out_loss"] for c in sel.candidates)
        kept.append(dict(scene=scene, guides=", ".join(k["guides"]) or "(none)",
                         parameterisation=k["kind"], params=k["n_params"],
                         held_out_relmse=k["held_out_loss"], best_candidate_relmse=best,
                         candidates=len(sel.candidates)))
    rep.text("## What model selection kept, per scene",
             f"a-trous, 4 spp, {side}x{side}, train seed 11, held-out seed 12, reference 1024 "
             f"spp; kept: the fewest parameters within {sel.tol:.0%} of the best held-out relMSE.")
    rep.table(kept, stem=f"{rep.name}_selection")


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--parts", nargs="+", default=["jacobian", "timing", "quality", "selection"])
    p.add_argument("--max-steps", type=int, default=50)
    p.add_argument("--timing-size", type=int, default=256, help="timing frame size (square)")
    p.add_argument("--solvers", nargs="+", default=list(F.SOLVERS), help="solvers timed")
    p.add_argument("--name", default="fitting", help="report name (NAME.md), e.g. when "
                   "running one part apart")
    a = p.parse_args(argv)
    big, small, side = ((64, 64), (32, 32), 16) if a.quick else ((256, 256), (128, 128), 64)
    big = big if a.quick else (a.timing_size, a.timing_size)
    rep = Report(a.name, a.out, dict(parts=a.parts, max_steps=a.max_steps, quick=a.quick,
                                     timing_size=big[0], solvers=a.solvers),
                 title="Fitting filter parameters (jaxopt, optimistix) and the ideal linear filter",
                 command=" ".join(["python -m studies.fitting", *(argv or sys.argv[1:])]))
    if "jacobian" in a.parts:
        train, _, ref, _ = _timing_data(big, 16 if a.quick else 256, a.cache)
        jacobian_cost(rep, train, ref.color, a.repeats)
    if "timing" in a.parts:
        timing(rep, big, 16 if a.quick else 256, a.max_steps, a.cache, tuple(a.solvers))
    if "quality" in a.parts:
        quality(rep, small, a.cache, a.max_steps, 4 if a.quick else 8)
    if "selection" in a.parts:
        selection(rep, a.cache, side, a.max_steps)
    print(f"wrote {rep.write()}")


if __name__ == "__main__":
    main()
