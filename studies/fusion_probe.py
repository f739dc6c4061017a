"""Where the joint bilateral's time goes under XLA:CPU: the library against one-fusion forms.

    python -m studies.fusion_probe [--size 512] [--repeats 9] [--json FILE]

Issue 3 asks for the joint bilateral (colour, normal, depth) at radius 2 to match OpenCV. This
study times, alternated in one process (medians after warm-up, compile time apart):

- the library's ``joint_bilateral`` (``jaxdenoise.xla.jit``: banded, each tap's weight plane
  written to memory, then summed);
- the same filter written as one unrolled expression over static slices of zero-padded planes,
  which XLA compiles into a single loop fusion whose output is (H, W, 3): no weight plane is
  written, but every output channel recomputes every tap's weight (3x the exp and log); under
  XLA's default (fusion) emitters and the loop emitters of ``jaxdenoise.xla.jit``;
- that expression without the mask of taps outside the image (one plane fewer in the fusion;
  the same output here, see ``one_fusion_jbf``);
- and with max(0, n.n')^32 by five squarings instead of exp(32 log(n.n')), the form of the
  issue's feasibility check (a static integer exponent, not differentiable in sigma_n, so the
  library cannot use it);
- OpenCV's ``jointBilateralFilter`` at d = 5 (when opencv-contrib is installed);

and, as the bandwidth that bounds a per-tap pass, the time per element of an elementwise sum
of k planes. Every variant's output is compared with the library's. Writes
studies/results/fusion_probe.md (and ``--json``).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

if __name__ == "__main__" and "XLA_FLAGS" not in os.environ:  # as bench_filters, before JAX
    os.environ["XLA_FLAGS"] = "--xla_cpu_prefer_vector_width=512"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxdenoise import filters as F  # noqa: E402
from jaxdenoise.filters.factors import DOT_TINY, depth_gradient  # noqa: E402
from jaxdenoise.io import atomic_write_text  # noqa: E402
from jaxdenoise.xla import COMPILER_OPTIONS, jit  # noqa: E402
from studies.bench_filters import (JBF_FACTORS, JBF_PARAMS, alternated, compiled,  # noqa: E402
                                   opencv_jbf, scene)

RESULTS = Path(__file__).parent / "results"
RADIUS = 2


def one_fusion_jbf(x, guides, p, radius=RADIUS, squarings=None, border=True):
    """The library's joint bilateral (spatial, colour, normal, relative depth plane; centre
    weight 1, taps outside the image weight 0) as one expression: (H, W, 3) -> (H, W, 3).
    ``squarings``: k gives max(0, n.n')^(2^k) by k squarings (sigma_n must equal 2^k);
    ``border=False`` drops the mask of taps outside the image: zero-padded guides and image
    then take part within ``radius`` pixels of the border (weight ~0 there only while the
    zero-padded normals' DOT_TINY^sigma_n vanishes, as with sigma_n 32)."""
    # Every channel its own (H, W) plane: arithmetic on (3, H, W) stacks indexed per channel
    # made XLA's single fusion much slower.
    planes = lambda a: [a[..., i] for i in range(a.shape[-1])]
    xc, n, (z,) = planes(x), planes(guides["normal"]), planes(guides["depth"])
    h, w = z.shape
    gy, gx = depth_gradient(z[None])
    c_col = 0.5 / (p["sigma_color"] ** 2)
    c_z = 0.5 / (p["sigma_depth"] * jnp.maximum(jnp.abs(z), 1e-6)) ** 2
    c_s = 0.5 / (p["sigma_s"] ** 2)
    r = radius
    pad = lambda a: jnp.pad(a, r)
    xq, nq, zq, valid = [pad(a) for a in xc], [pad(a) for a in n], pad(z), pad(jnp.ones_like(z))
    # Materialised: otherwise XLA fuses these cheap producers into the one fusion, where every
    # tap and output channel recomputes them (the depth slopes, the division in c_z).
    xq, nq, zq, valid, gy, gx, c_z = jax.lax.optimization_barrier((xq, nq, zq, valid, gy, gx, c_z))
    win = lambda a, dy, dx: a[r + dy:r + dy + h, r + dx:r + dx + w]
    num, den = [0.0] * 3, 0.0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dy == 0 and dx == 0:
                wt = jnp.ones((h, w), x.dtype)
            else:
                dc = [win(a, dy, dx) - b for a, b in zip(xq, xc)]
                dot = sum(win(a, dy, dx) * b for a, b in zip(nq, n))
                d = win(zq, dy, dx) - z - dy * gy - dx * gx
                logw = -c_s * (dy * dy + dx * dx) - c_col * sum(e * e for e in dc) - c_z * d * d
                if squarings is None:
                    wt = jnp.exp(logw + p["sigma_n"] * jnp.log(jnp.clip(dot, DOT_TINY, 1.0)))
                else:
                    power = jnp.maximum(dot, 0.0)
                    for _ in range(squarings):
                        power = power * power
                    wt = jnp.exp(logw) * power
                wt = wt * win(valid, dy, dx) if border else wt
            num = [acc + wt * win(a, dy, dx) for acc, a in zip(num, xq)]
            den = den + wt
    return jnp.stack([v / den for v in num], axis=-1)


def fusion_count(comp) -> int:
    """Fusions in the compiled HLO, all computations (loop bodies included)."""
    return len(re.findall(r"= \S+ fusion\(", comp.as_text()))


def plane_sum_ns(size, ks, repeats):
    """ns per element of an elementwise sum of k (size, size) planes, for each k."""
    rng = np.random.default_rng(0)
    out = {}
    for k in ks:
        planes = [jnp.asarray(rng.random((size, size), np.float32)) for _ in range(k)]
        comp = jax.jit(lambda *a: sum(a)).lower(*planes).compile()
        jax.block_until_ready(comp(*planes))
        (t,) = alternated([lambda: comp(*planes)], repeats)
        out[k] = t / (size * size) * 1e9
    return out


def run(size=512, repeats=9):
    color, guides, _ = scene(size)
    params = {k: jnp.float32(v) for k, v in JBF_PARAMS.items()}
    args = (color, params, guides)
    squarings = int(round(np.log2(JBF_PARAMS["sigma_n"])))
    assert 2 ** squarings == JBF_PARAMS["sigma_n"], "the squaring variant needs sigma_n = 2^k"
    lib = lambda x, p, g: F.joint_bilateral(x, g, p, radius=RADIUS, factors=JBF_FACTORS)
    form = lambda **kw: (lambda x, p, g: one_fusion_jbf(x, g, p, **kw))
    exact, no_border = form(), form(border=False)
    squared = form(squarings=squarings, border=False)
    variants = [("library (banded, weight planes)", "loop (xla.jit)", jit(lib)),
                ("one fusion, exact", "fusion (jax.jit)", jax.jit(exact)),
                ("one fusion, exact", "loop (xla.jit)",
                 jax.jit(exact, compiler_options=COMPILER_OPTIONS)),
                ("one fusion, no border mask", "fusion (jax.jit)", jax.jit(no_border)),
                ("one fusion, no border mask, (n.n')^32 by squaring", "fusion (jax.jit)",
                 jax.jit(squared))]
    rows, calls, outs = [], [], []
    for name, emitters, fn in variants:
        compile_s, _, comp = compiled(fn, args)
        outs.append(np.asarray(comp(*args)))
        rows.append({"variant": name, "emitters": emitters, "fusions": fusion_count(comp),
                     "compile_s": compile_s})
        calls.append(lambda comp=comp: comp(*args))
    cv = opencv_jbf(RADIUS, color, np.ascontiguousarray(guides["normal"]))
    times = alternated(calls + ([cv] if cv else []), repeats)
    mp = size * size / 1e6
    cv_mps = mp / times[-1] if cv else float("nan")
    for row, t, o in zip(rows, times, outs):
        diff = np.abs(o - outs[0])
        row.update(ms=t * 1e3, mps=mp / t, over_opencv=mp / t / cv_mps,
                   max_abs_diff=float(diff.max()),
                   max_abs_diff_inside=float(diff[RADIUS:-RADIUS, RADIUS:-RADIUS].max()))
    return {"size": size, "repeats": repeats, "radius": RADIUS, "jax_version": jax.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "load_1min": os.getloadavg()[0],
            "opencv_mps": cv_mps, "variants": rows,
            "plane_sum_ns_per_element": plane_sum_ns(size, (2, 6, 12, 18), repeats)}


def report(res) -> str:
    lines = ["# fusion_probe", "",
             f"`python -m studies.fusion_probe --size {res['size']} --repeats {res['repeats']}`"
             f": joint bilateral (colour, normal, depth) r{res['radius']} forward at "
             f"{res['size']}x{res['size']}, medians of {res['repeats']} alternated runs, jax "
             f"{res['jax_version']}, XLA_FLAGS=`{res['xla_flags']}`, 1-minute load "
             f"{res['load_1min']:.1f}; OpenCV jointBilateralFilter d=5: "
             f"{res['opencv_mps']:.1f} MP/s.", "",
             "| variant | emitters | fusions | compile s | ms | MP/s | x OpenCV | max abs diff "
             f"(all / {res['radius']} px in) |", "|---|---|---|---|---|---|---|---|"]
    for r in res["variants"]:
        lines.append(f"| {r['variant']} | {r['emitters']} | {r['fusions']} | "
                     f"{r['compile_s']:.1f} | {r['ms']:.1f} | {r['mps']:.1f} | "
                     f"{r['over_opencv']:.2f} | {r['max_abs_diff']:.1e} / "
                     f"{r['max_abs_diff_inside']:.1e} |")
    lines += ["", "Elementwise sum of k planes (the bandwidth that bounds one pass over a tap's "
              "planes):", "", "| k planes | ns per element |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in res["plane_sum_ns_per_element"].items()]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=512, help="image side (default 512)")
    ap.add_argument("--repeats", type=int, default=9, help="timed runs per variant")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON")
    a = ap.parse_args(argv)
    res = run(a.size, a.repeats)
    text = report(res)
    RESULTS.mkdir(exist_ok=True)
    atomic_write_text(RESULTS / "fusion_probe.md", text)
    if a.json:
        atomic_write_text(a.json, json.dumps(res, indent=1))
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
