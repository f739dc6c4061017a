"""Numerical extremes: every classical method on stress inputs, against a float64 NumPy oracle.

    nice -n 10 python -m studies.extremes [--quick]   (16x16 images; --quick: 8x8, 2 cases)

For each case (sigmas 1e-6 and 1e6, HDR 1e4 and 1e6, fireflies, zero albedo, zero variance,
1x1, 1xN and non-square images, float16 and float64 inputs, per-pixel parameter maps spanning
1e-6..1e6) and each classical denoiser (``jaxdenoise.classical``), the table says whether the
output is finite, whether the gradient (w.r.t. the parameters and the colour, of a random linear
functional of the output) is finite, and the error against an independent float64 NumPy
evaluation of the same formulas (the ones the factor docstrings of ``jaxdenoise.filters.factors``
state), as max |ours - oracle| / max |oracle|.

The oracle is written plainly: products of weights in float64, taps outside the image skipped,
one pixel-parallel array expression per tap. It shares no code with the filters, so it checks
the log-domain, centre-anchored evaluation of the library, not itself.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import color
from jaxdenoise.classical import NAMED, ATrous, Bilateral, Gaussian, JointBilateral
from jaxdenoise.filters import B3
from jaxdenoise.frame import Frame
from jaxdenoise.pipeline import ALBEDO_EPS
from jaxdenoise.progress import Progress
from jaxdenoise.xla import jit

from studies import common

METHODS = ("gaussian", "bilateral", "joint_bilateral", "atrous", "svgf_spatial")
# the static supports of the denoisers at their defaults (the oracle's loops)
GAUSSIAN_RADIUS, BILATERAL_RADIUS = Gaussian().radius, Bilateral().radius
JBF_RADIUS, LEVELS = JointBilateral().radius, ATrous().levels
LUMA = np.asarray(color.LUMA)  # float64, as the study's reference arithmetic

# -- the float64 oracle -----------------------------------------------------------------------


def _shift(a, dy, dx):
    """a[p + (dy, dx)] for every p of an (H, W, ...) array, and the mask of p where it exists."""
    h, w = a.shape[:2]
    out = np.zeros_like(a)
    ok = np.zeros((h, w), bool)
    if abs(dy) >= h or abs(dx) >= w:
        return out, ok
    ys, xs = slice(max(0, -dy), min(h, h - dy)), slice(max(0, -dx), min(w, w - dx))
    yq, xq = slice(max(0, dy), min(h, h + dy)), slice(max(0, dx), min(w, w + dx))
    out[ys, xs] = a[yq, xq]
    ok[ys, xs] = True
    return out, ok


def _depth_gradient(z):
    """(H, W) -> (dz/dy, dz/dx): of forward and backward differences the smaller magnitude."""
    def along(axis):
        n = z.shape[axis]
        if n == 1:
            return np.zeros_like(z)
        d = np.diff(z, axis=axis)
        fwd = np.concatenate([d, np.take(d, [n - 2], axis=axis)], axis=axis)
        bwd = np.concatenate([np.take(d, [0], axis=axis), d], axis=axis)
        return np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd)
    return along(0), along(1)


def _blur3(v):
    p = np.pad(v, 1, mode="edge")
    k = (0.25, 0.5, 0.25)
    rows = sum(k[i] * p[:, i:i + v.shape[1]] for i in range(3))
    return sum(k[i] * rows[i:i + v.shape[0]] for i in range(3))


def _weight(kind, s, fp, fq, dy, dx):
    """The edge-stopping weight of one factor at tap (dy, dx), float64, as documented."""
    if kind == "spatial":
        return np.exp(-(dy * dy + dx * dx) / (2 * s * s))
    if kind == "color":
        return np.exp(-np.sum((fp["x"] - fq["x"]) ** 2, -1) / (2 * s * s))
    if kind == "normal":
        dot = np.sum(fp["n"] * fq["n"], -1)
        return np.clip(dot, 1.8e-35, 1.0) ** s
    if kind == "depth":
        gy, gx = fp["grad"]
        d = (fq["z"] - fp["z"] - dy * gy - dx * gx) / np.maximum(np.abs(fp["z"]), 1e-6)
        return np.exp(-d * d / (2 * s * s))
    if kind == "luminance_svgf":
        sd = np.sqrt(_blur3(fp["v"]) + 1e-10)
        return np.exp(-np.abs(fp["l"] - fq["l"]) / (s * sd + 1e-10))
    if kind == "depth_svgf":
        gy, gx = fp["grad"]
        return np.exp(-np.abs(fp["z"] - fq["z"]) / (s * np.abs(dy * gy + dx * gx) + 1e-6))
    raise KeyError(kind)


def oracle_filter(x, v, guides, taps, factors):
    """sum_q w x_q / sum_q w over ``taps`` [(dy, dx, spatial weight)]; factors [(kind, sigma)].

    x (H, W, C), v (H, W) or None, guides: 'n' (H, W, 3), 'z' (H, W). Returns (out, vout)."""
    fp = {"x": x, "l": x @ LUMA if x.shape[-1] == 3 else x[..., 0], "v": v, **guides}
    if "z" in guides:
        fp["grad"] = _depth_gradient(guides["z"])
    num, den = x.copy(), np.ones(x.shape[:2])
    vnum = None if v is None else v.copy()
    for dy, dx, s0 in taps:
        fq, ok = {}, None
        for k in ("x", "l", "n", "z", "v"):
            if fp.get(k) is not None:
                fq[k], ok = _shift(fp[k], dy, dx)
        w = s0 * ok
        for kind, sigma in factors:
            w = w * _weight(kind, sigma, fp, fq, dy, dx)
        num += w[..., None] * fq["x"]
        den += w
        if v is not None:
            vnum += w * w * fq["v"]
    return num / den[..., None], None if v is None else vnum / (den * den)


def _dense(r):
    return [(dy, dx, 1.0) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx]


def _b3(level):
    s, h0 = 2 ** level, B3[2] * B3[2]
    return [((i - 2) * s, (j - 2) * s, B3[i] * B3[j] / h0)
            for i in range(5) for j in range(5) if (i, j) != (2, 2)]


def _lvl(p, i):
    p = np.asarray(p, np.float64)
    return p[i] if p.ndim in (1, 3) else p


def oracle_method(name, f: Frame, p: dict):
    """The float64 oracle of classical denoiser ``name`` (``classical.NAMED``): demodulate,
    filter, remodulate."""
    c = np.asarray(f.color, np.float64)
    a = np.asarray(f.albedo, np.float64) if f.albedo is not None else None
    v = np.asarray(f.variance, np.float64)[..., 0] if f.variance is not None else None
    if a is not None:
        a = np.where(a > ALBEDO_EPS, a, 1.0)
        c = c / a
        if v is not None:
            v = v / (a @ LUMA) ** 2
    g = {}
    if f.normal is not None:
        g["n"] = np.asarray(f.normal, np.float64)
    if f.depth is not None:
        g["z"] = np.asarray(f.depth, np.float64)[..., 0]
    p = {k: np.asarray(val, np.float64) for k, val in p.items()}
    if name == "gaussian":
        r = GAUSSIAN_RADIUS
        out = oracle_filter(c, None, {}, [(0, d, 1.0) for d in range(-r, r + 1) if d],
                            [("spatial", p["sigma_s"])])[0]
        out = oracle_filter(out, None, {}, [(d, 0, 1.0) for d in range(-r, r + 1) if d],
                            [("spatial", p["sigma_s"])])[0]
    elif name == "bilateral":
        out = oracle_filter(c, None, {}, _dense(BILATERAL_RADIUS),
                            [("spatial", p["sigma_s"]), ("color", p["sigma_color"])])[0]
    elif name == "joint_bilateral":
        out = oracle_filter(c, None, g, _dense(JBF_RADIUS),
                            [("spatial", p["sigma_s"]), ("color", p["sigma_color"]),
                             ("normal", p["sigma_n"]), ("depth", p["sigma_depth"])])[0]
    elif name == "atrous":
        out = c
        for i in range(LEVELS):
            out = oracle_filter(out, None, g, _b3(i),
                                [("color", _lvl(p["sigma_color"], i)),
                                 ("normal", _lvl(p["sigma_n"], i)),
                                 ("depth", _lvl(p["sigma_depth"], i))])[0]
    elif name == "svgf_spatial":
        out = c
        for i in range(LEVELS):
            out, v = oracle_filter(out, v, g, _b3(i),
                                   [("luminance_svgf", _lvl(p["sigma_l"], i)),
                                    ("normal", _lvl(p["sigma_n"], i)),
                                    ("depth_svgf", _lvl(p["sigma_z"], i))])
    else:
        raise KeyError(name)
    return out * a if a is not None else out


# -- the cases --------------------------------------------------------------------------------


def base_frame(h, w, seed=0):
    """A small synthetic frame: two planes (a floor and a wall) split by a depth edge, textured
    albedo, normals of each plane, noisy illumination and its luminance variance."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    wall = x >= w / 2
    normal = np.where(wall[..., None], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    depth = np.where(wall, 3.0, 1.0 + 0.1 * y)[..., None]
    albedo = np.where(wall[..., None], [0.7, 0.3, 0.2], [0.4, 0.6, 0.8])
    albedo = albedo * (0.5 + 0.5 * ((x.astype(int) // 2 + y.astype(int) // 2) % 2))[..., None]
    illum = 0.5 + 0.4 * rng.standard_normal((h, w, 3))
    illum = np.abs(illum)
    var = np.full((h, w, 1), 0.16 / 4)
    return Frame(color=(illum * albedo).astype(np.float32), albedo=albedo.astype(np.float32),
                 normal=normal.astype(np.float32), depth=depth.astype(np.float32),
                 variance=var.astype(np.float32))


def _scale_params(defaults, value):
    return {k: np.full(np.shape(v), value, np.float32) for k, v in defaults.items()}


def _maps(defaults, shape, seed=1):
    """Per-pixel maps (per level for per-level parameters), log-uniform in [1e-6, 1e6]."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, v in defaults.items():
        lead = np.shape(v)
        out[k] = (10.0 ** rng.uniform(-6, 6, lead + shape)).astype(np.float32)
    return out


def cases(size):
    """name -> (description, frame builder () -> Frame, params builder (defaults, hw) -> dict)."""
    n = size
    keep = lambda d, hw: d
    hdr = lambda s: lambda: _scaled(base_frame(n, n), s)
    return {
        "typical": ("values near 1, default parameters", lambda: base_frame(n, n), keep),
        "sigma_1e-6": ("every parameter 1e-6", lambda: base_frame(n, n),
                       lambda d, hw: _scale_params(d, 1e-6)),
        "sigma_1e6": ("every parameter 1e6", lambda: base_frame(n, n),
                      lambda d, hw: _scale_params(d, 1e6)),
        "hdr_1e4": ("colour x 1e4 (variance x 1e8)", hdr(1e4), keep),
        "hdr_1e6": ("colour x 1e6 (variance x 1e12)", hdr(1e6), keep),
        "fireflies": ("3% of pixels at 1e5", lambda: _fireflies(base_frame(n, n)), keep),
        "zero_albedo": ("albedo 0 everywhere", lambda: _zero(base_frame(n, n), "albedo"), keep),
        "zero_variance": ("variance 0 everywhere", lambda: _zero(base_frame(n, n), "variance"),
                          keep),
        "1x1": ("a single pixel", lambda: base_frame(1, 1), keep),
        "1xN": (f"one row of {2 * n + 1} pixels", lambda: base_frame(1, 2 * n + 1), keep),
        "non_square": (f"{n // 2 - 1}x{n + 5}", lambda: base_frame(n // 2 - 1, n + 5), keep),
        "float16": ("every buffer float16", lambda: _cast(base_frame(n, n), np.float16), keep),
        "float64": ("every buffer float64 (JAX runs float32 unless x64 is enabled)",
                    lambda: _cast(base_frame(n, n), np.float64), keep),
        "maps_extreme": ("per-pixel parameter maps log-uniform in [1e-6, 1e6]",
                         lambda: base_frame(n, n), lambda d, hw: _maps(d, hw)),
    }


QUICK_CASES = ("sigma_1e-6", "1x1")


def _scaled(f, s):
    return f._replace(color=(f.color * s).astype(np.float32),
                      variance=(f.variance * s * s).astype(np.float32))


def _fireflies(f, frac=0.03, seed=2):
    rng = np.random.default_rng(seed)
    c = f.color.copy()
    c[rng.random(c.shape[:2]) < frac] = 1e5
    return f._replace(color=c)


def _zero(f, field):
    return f._replace(**{field: np.zeros_like(getattr(f, field))})


def _cast(f, dtype):
    return Frame(*[None if a is None else np.asarray(a).astype(dtype) for a in f])


# -- the measurement --------------------------------------------------------------------------


def defaults(method_name) -> dict:
    """The named parameters of classical denoiser ``method_name`` at its defaults."""
    return NAMED[method_name]().parameters()


def _loss(d, color, frame, ct):
    return jnp.sum(d(frame._replace(color=color)).color.astype(jnp.float32) * ct)


# the denoiser and the frame are arguments: every case of one method, shape and dtype reuses
# one compilation; the gradient is taken w.r.t. the denoiser's leaves (its parameters)
_grad = jit(jax.grad(_loss, argnums=(0, 1)))


def _failure(e: Exception) -> str:
    return f"{type(e).__name__}: {str(e).strip().splitlines()[0][:120]}"


def measure(method_name, frame, params):
    """{finite, grad_finite, error, dtype, note} of one method on one case; an exception
    raised by the library is recorded in ``note`` (finite: no), not propagated."""
    row = {"finite": False, "grad_finite": False, "error": float("nan"), "dtype": "-",
           "note": ""}
    try:
        d = NAMED[method_name]().replace_parameters(**params)
        out = np.asarray(common.denoise_color()(d, frame))
    except Exception as e:  # the study reports failures, it does not stop at them
        row["note"] = "forward raised " + _failure(e)
        return row
    row.update(finite=bool(np.all(np.isfinite(out))), dtype=str(out.dtype))
    ct = np.random.default_rng(3).standard_normal(out.shape).astype(np.float32)
    try:
        gp, gc = _grad(d, jnp.asarray(frame.color), frame, ct)
        grads = [np.asarray(g, np.float64) for g in jax.tree.leaves((gp, gc))]
        row["grad_finite"] = bool(all(np.all(np.isfinite(g)) for g in grads))
    except Exception as e:
        row["note"] = "gradient raised " + _failure(e)
    ref = oracle_method(method_name, frame, params)
    scale = np.max(np.abs(ref))
    if row["finite"]:
        row["error"] = float(np.max(np.abs(out.astype(np.float64) - ref)) / scale) \
            if scale > 0 else float(np.max(np.abs(out)))
    return row


def summary(rows, raised, bad, worst) -> str:
    ok = len(rows) - len(raised) - len(bad)
    name = lambda rs: ", ".join(f"{r['case']}/{r['method']}" for r in rs)
    return (f"Summary: {ok} of {len(rows)} (case, method) pairs have finite output and gradient;"
            f" largest error against the float64 oracle {worst['error']:.3g} ({worst['case']}, "
            f"{worst['method']})." + (f" Non-finite: {name(bad)}." if bad else "")
            + (f" The library raised an error (see note) on: {name(raised)}." if raised else ""))


def main(argv=None):
    args = common.parser(__doc__).parse_args(argv)
    args.size = 8 if args.quick else 16
    all_cases = cases(args.size)
    names = QUICK_CASES if args.quick else tuple(all_cases)
    methods = METHODS[:2] if args.quick else METHODS
    rep = common.Report("extremes", args.out, {"image size": f"{args.size}x{args.size}",
                                               "cases": len(names), "methods": len(methods)},
                        title="Numerical extremes")
    rep.text("Each classical denoiser (`jaxdenoise.classical`, called on the frame: "
             "demodulation included) on "
             "stress inputs. *finite*: the output has no NaN/Inf; *grad finite*: the gradient "
             "of a random linear functional of the output w.r.t. every parameter and the "
             "colour is finite; *error*: max |ours - oracle| / max |oracle| against an "
             "independent float64 NumPy evaluation of the documented formulas "
             "(`studies/extremes.py: oracle_method`).")
    rows = []
    with Progress(len(names) * len(methods), "extremes") as bar:
        for case in names:
            desc, make_frame, make_params = all_cases[case]
            frame = make_frame()
            for mname in methods:
                params = make_params(defaults(mname), frame.color.shape[:2])
                r = measure(mname, frame, params)
                rows.append({"case": case, "input": desc, "method": mname, **r})
                bar.update(1)
    rep.text("| case | input |\n|---|---|\n" + "\n".join(
        f"| {c} | {all_cases[c][0]} |" for c in names))
    rep.table(rows, ["case", "method", "finite", "grad_finite", "error", "dtype", "note"])
    raised = [r for r in rows if r["note"]]
    bad = [r for r in rows if not (r["finite"] and r["grad_finite"]) and not r["note"]]
    worst = max(rows, key=lambda r: -1 if math.isnan(r["error"]) else r["error"])
    rep.text(summary(rows, raised, bad, worst))
    path = rep.write()
    print(path.read_text())
    return rows


if __name__ == "__main__":
    main()
