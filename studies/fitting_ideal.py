"""The ideal linear filter from enough seeds, against default and fitted filters of its support.

For each scene and radius r (support (2r+1)^2, K weights per pixel), the ideal linear filter
(``jaxdenoise.ideal``, solved for relMSE, ridge 1e-3) is solved from N independent 4-spp renders
(training seeds 100, 101, ...) against one 1024-spp reference (seed 1000), for several N: from
N C < K equations per pixel (a trivial bound) to N C >> K. 'in-sample' is its relMSE on those N
renders, the lower bound of any linear filter of that support on them (up to the ridge);
'held-out' its weights applied to other seeds (2000, 2001, ...); 'held-out, ref 2' the same
against an independent reference (seed 1001), since per-pixel weights solved against one
reference also fit that reference's own noise (about half the 'reference 1 vs 2' row, the two
references' relMSE). Next to it, on the same renders:
Gaussian, bilateral and joint bilateral (normal, depth) filters of the same radius, the
library's denoisers (``jaxdenoise.classical`` at radius r: albedo demodulation, direct and
indirect apart; joint bilateral r=5 is the ``joint_bilateral`` method), with default parameters
and with global parameters fitted (L-BFGS, relMSE) on the first ``--fit-seeds`` training seeds. A PNG shows the ideal weights at
three pixels across the strongest edge of the reference farther than r + 2 pixels from an emitter.

    python -m studies.fitting_ideal                 # cornell, 128x128, r = 2 and 5
    python -m studies.fitting_ideal --quick         # smoke test (32x32, few seeds)
"""

from __future__ import annotations

import sys
import time

import numpy as np

from jaxdenoise import fit as F
from jaxdenoise.color import luminance
from jaxdenoise.classical import Bilateral, Gaussian, JointBilateral
from jaxdenoise.ideal import apply_linear, ideal_linear_filter

from .common import Report, figure, parser, render_cached, save_figure

RIDGE = 1e-3


def _relmse(x, ref):
    return float(np.mean((np.asarray(x) - ref) ** 2 / (ref ** 2 + 0.01)))


def same_support(radius: int) -> dict:
    """name -> classical denoiser of support (2r+1)^2, at its default parameters."""
    return {"gaussian": Gaussian(radius=radius), "bilateral": Bilateral(radius=radius),
            "joint bilateral": JointBilateral(radius=radius)}


def _edge_pixels(ref, radius):
    """Three pixels across the strongest edge of log luminance, away from borders and emitters."""
    lum = np.log(luminance(np.asarray(ref, np.float64)) + 0.01)
    gy, gx = np.gradient(lum)
    mag = np.hypot(gy, gx)
    m = radius + 2
    mag[:m], mag[-m:], mag[:, :m], mag[:, -m:] = 0, 0, 0, 0
    light = np.pad(ref.max(-1) > 1.0, m)   # the light's rim: brightest, least telling edge
    near = np.zeros_like(mag, bool)
    for dy in range(2 * m + 1):
        for dx in range(2 * m + 1):
            near |= light[dy:dy + mag.shape[0], dx:dx + mag.shape[1]]
    mag[near] = 0
    y, x = np.unravel_index(np.argmax(mag), mag.shape)
    dy, dx = (int(np.sign(gy[y, x])), 0) if abs(gy[y, x]) >= abs(gx[y, x]) else \
        (0, int(np.sign(gx[y, x])))
    return [(y - dy, x - dx), (y, x), (y + dy, x + dx)]


def weight_figure(path, scene, ref, solved):
    """Reference crop and the ideal weights at three pixels across an edge, one row per radius."""
    from jaxdenoise.tonemap import tonemap
    rmax = max(solved)
    pix = _edge_pixels(ref, rmax)
    fig, axes = figure(len(solved), 4, figsize=(11, 2.8 * len(solved)), squeeze=False)
    cy, cx = pix[1]
    for row, (radius, weights) in enumerate(sorted(solved.items())):
        h = 2 * rmax + 2
        crop = np.asarray(tonemap(ref))[max(cy - h, 0):cy + h + 1, max(cx - h, 0):cx + h + 1]
        ax = axes[row, 0]
        ax.imshow(np.clip(crop, 0, 1), interpolation="nearest")
        for (y, x), c in zip(pix, ("c", "m", "y")):
            ax.plot(x - max(cx - h, 0), y - max(cy - h, 0), "s", mfc="none", mec=c, ms=6)
        ax.set_title(f"reference around ({cy}, {cx})", fontsize=9)
        k = 2 * radius + 1
        lim = max(float(np.abs(weights[y, x]).max()) for y, x in pix)
        for col, ((y, x), c) in enumerate(zip(pix, ("c", "m", "y"))):
            ax = axes[row, col + 1]
            im = ax.imshow(np.asarray(weights[y, x]).reshape(k, k), cmap="RdBu_r",
                           vmin=-lim, vmax=lim, interpolation="nearest")
            ax.set_title(f"r={radius} weights at ({y}, {x}) [{c}]", fontsize=9)
        fig.colorbar(im, ax=axes[row, -1], fraction=0.046, pad=0.04)
    for ax in axes.ravel():
        ax.set_xticks([]), ax.set_yticks([])
    fig.suptitle(f"Ideal linear filter weights across an edge, {scene} (4 spp)", fontsize=10)
    return save_figure(fig, path)


def scene_rows(rep, scene, size, radii, counts, n_held, fit_seeds, max_steps, cache):
    ref = render_cached(scene, spp=1024, size=size, seed=1000, cache=cache)[0].color
    ref2 = render_cached(scene, spp=1024, size=size, seed=1001, cache=cache)[0].color
    n_max = max(max(c) for c in counts.values())
    train = [render_cached(scene, spp=4, size=size, seed=100 + i, cache=cache)[0]
             for i in range(n_max)]
    held = [render_cached(scene, spp=4, size=size, seed=2000 + i, cache=cache)[0]
            for i in range(n_held)]
    x_train = np.stack([f.color for f in train])
    x_held = np.stack([f.color for f in held])
    rows, solved = [], {}

    def row(held_ref2=None, **r):
        rows.append(dict(scene=scene, **r, held_out_ref2=held_ref2))
        print(rows[-1], flush=True)

    row(radius="-", filter="reference 1 vs 2 (1024 spp)", params="-", seeds="-",
        held_ref2=_relmse(ref, ref2), time_s=0.0)
    row(radius="-", filter="noisy 4 spp", params="-", seeds=n_max,
        in_sample=_relmse(x_train, ref[None]), held_out=_relmse(x_held, ref[None]),
        held_ref2=_relmse(x_held, ref2[None]), time_s=0.0)
    for radius in radii:
        k = (2 * radius + 1) ** 2
        for n in counts[radius]:
            t = time.perf_counter()
            ideal = ideal_linear_filter(x_train[:n], ref, radius=radius, ridge=RIDGE,
                                        loss="relmse", chunk_rows=max(1, 2048 // n))
            secs = time.perf_counter() - t
            y_held = np.asarray(apply_linear(x_held, ideal.weights, radius))
            row(radius=radius, filter="ideal linear", params=f"{k} per pixel", seeds=n,
                equations_per_weight=round(3 * n / k, 2),
                in_sample=_relmse(ideal.filtered, ref[None]),
                held_out=_relmse(y_held, ref[None]), held_ref2=_relmse(y_held, ref2[None]),
                time_s=secs)
        solved[radius] = np.asarray(ideal.weights)
        for name, d in same_support(radius).items():
            p0 = d.parameters()
            fitted = F.fit(d, train[:fit_seeds], [ref] * fit_seeds,
                           solver="lbfgs", max_steps=max_steps)
            for label, params in (("default", p0), ("fitted", fitted.params)):
                row(radius=radius, filter=f"{name} r={radius}, {label}",
                    params=len(p0), seeds=n_max if label == "default" else fit_seeds,
                    in_sample=F.evaluate(d, params, train, [ref] * n_max),
                    held_out=F.evaluate(d, params, held, [ref] * n_held),
                    held_ref2=F.evaluate(d, params, held, [ref2] * n_held),
                    time_s=fitted.report["time_s"] if label == "fitted" else 0.0)
    png = weight_figure(rep.out / f"{rep.name}_{scene}_weights.png", scene, ref, solved)
    return rows, (png, f"Ideal weights, {scene} (ridge {RIDGE}, {n_max} seeds), at three pixels "
                       "across the strongest edge of the reference; red positive, blue negative.")


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell"])
    p.add_argument("--size", type=int, default=128, help="square frame size")
    p.add_argument("--radii", nargs="+", type=int, default=[2, 5])
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="training seed counts for r=2 (default 8 32 128 256); r>2 uses the "
                   "first, a middle and the last")
    p.add_argument("--held-out", type=int, default=16, help="held-out seeds")
    p.add_argument("--fit-seeds", type=int, default=2, help="seeds the filters are fitted on")
    p.add_argument("--max-steps", type=int, default=25)
    p.add_argument("--name", default="fitting_ideal")
    a = p.parse_args(argv)
    size = 32 if a.quick else a.size
    seeds = a.seeds or ([2, 8] if a.quick else [8, 32, 128, 256])
    counts = {r: seeds if r <= 2 else sorted({seeds[0], seeds[len(seeds) // 2], seeds[-1]})
              for r in a.radii}
    held = 2 if a.quick else a.held_out
    fit_seeds = min(a.fit_seeds, max(seeds))
    rep = Report(a.name, a.out, dict(scenes=a.scenes, size=size, radii=a.radii, seeds=counts,
                                     held_out=held, fit_seeds=fit_seeds, ridge=RIDGE,
                                     max_steps=a.max_steps, quick=a.quick),
                 title="The ideal linear filter from enough seeds",
                 command=" ".join(["python -m studies.fitting_ideal", *(argv or sys.argv[1:])]))
    rows, images = [], []
    for scene in a.scenes:
        r, image = scene_rows(rep, scene, (size, size), a.radii, counts, held, fit_seeds,
                              a.max_steps, a.cache)
        rows, images = rows + r, images + [image]
    rep.text(f"## relMSE at 4 spp, {size}x{size}",
             "'in-sample': on the training renders (the ideal's own N seeds; the filters' "
             f"every training seed); 'held-out': on {held} other seeds; 'held_out_ref2': the "
             "same seeds against the independent reference. "
             "equations_per_weight: N C / K. A filter's 'seeds' is how many it was fitted on "
             "(defaults: not fitted). time_s: the solve or the fit, compilation included.")
    rep.table(rows, ["scene", "radius", "filter", "params", "seeds", "equations_per_weight",
                     "in_sample", "held_out", "held_out_ref2", "time_s"])
    for png, caption in images:
        rep.image(png, caption)
    print(f"wrote {rep.write()}")


if __name__ == "__main__":
    main()
