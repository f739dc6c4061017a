"""Convergence: the "White Room" progression, noisy against denoised from 1 to 1024 spp.

    nice -n 15 python -m studies.convergence [--scene whiteroom] [--size 64] [--ref-spp 4096]
                                              [--ref-seeds 1000 1001 ...]

Renders the scene at 1, 2, 4, ..., ``--max-spp`` samples per pixel (seed 0, cached), denoises
each with every method of ``peers.ours`` (the classical filters, the shipped MLP; OIDN when
installed), and plots relMSE against spp on
log axes: the noisy render, every method faintly, and the best method at 4 spp in bold
(``convergence.png``), with images of the noisy and the denoised frames next to the reference
(``convergence_images.png``). The equivalence: the spp at which the noisy render reaches the
denoised 4 spp relMSE, interpolated on the log-log curve (extrapolated with the measured slope
beyond ``--max-spp``, and then said so). The reference is the mean of ``--ref-seeds``
independent ``--ref-spp`` renders (with box-filtered pixels, the mean of N independent renders
of S spp is a render of N x S spp), so that references cached by other studies add up; relMSE
near the noisy curve's end carries about max-spp / (N x ref-spp) of reference noise, estimated
in the report from the two halves of the reference when N >= 2.
"""

from __future__ import annotations

import math

import numpy as np

from studies import common
from studies import peers as P


def equivalent_spp(spps, errors, target):
    """The spp where the log-log curve (spps, errors) crosses ``target``; (spp, extrapolated).

    Interpolates between the first bracketing pair of points; past the last point, extrapolates
    from it at the Monte Carlo rate (relMSE of an unbiased estimate falls as 1/spp)."""
    ls, le, lt = np.log(spps), np.log(errors), math.log(target)
    if lt >= le[0]:
        return float(spps[0]), False
    for i in range(len(spps) - 1):
        if le[i] >= lt >= le[i + 1]:
            t = (lt - le[i]) / (le[i + 1] - le[i]) if le[i + 1] != le[i] else 0.0
            return float(np.exp(ls[i] + t * (ls[i + 1] - ls[i]))), False
    return float(spps[-1] * errors[-1] / target), True


def main(argv=None):
    import jax

    from jaxdenoise import metrics
    from jaxdenoise.progress import Progress
    from jaxdenoise.tonemap import to_png8

    p = common.parser(__doc__)
    p.add_argument("--scene", default="whiteroom")
    p.add_argument("--size", type=int, default=64, help="image side (default %(default)s)")
    p.add_argument("--max-spp", type=int, default=1024)
    p.add_argument("--ref-spp", type=int, default=4096, help="spp of each reference render")
    p.add_argument("--ref-seeds", type=int, nargs="+", default=[1000],
                   help="seeds of the reference renders averaged (default %(default)s)")
    a = p.parse_args(argv)
    if a.quick:
        a.size, a.max_spp, a.ref_spp, a.repeats = 16, 8, 32, 1
    hw = (a.size, a.size)
    spps = [2 ** i for i in range(int(math.log2(a.max_spp)) + 1)]
    ref_total = a.ref_spp * len(a.ref_seeds)
    rep = common.Report("convergence", a.out, {
        "scene": a.scene, "size": f"{a.size}x{a.size}", "spp": f"1..{a.max_spp}",
        "reference spp": f"{ref_total} (mean of {len(a.ref_seeds)} x {a.ref_spp} spp, seeds "
                         f"{' '.join(map(str, a.ref_seeds))})"},
        title=f"Convergence: {a.scene}, noisy against denoised")
    if not a.quick and (a.size < 256 or ref_total < 8 * a.max_spp):
        rep.text(f"**Reduced configuration.** {a.size}x{a.size} pixels and a {ref_total} spp "
                 f"reference for a 1..{a.max_spp} spp progression: the reference's own noise "
                 f"(about {a.max_spp / ref_total:.2g} of the noisy error at {a.max_spp} spp) "
                 "flattens the end of the noisy curve.")
    parts = [np.asarray(common.render_cached(a.scene, spp=a.ref_spp, size=hw, seed=s,
                                             cache=a.cache)[0].color, np.float64)
             for s in a.ref_seeds]
    ref = np.mean(parts, axis=0).astype(np.float32)
    if len(parts) >= 2:
        half = len(parts) // 2
        halves = [np.mean(parts[:half], 0), np.mean(parts[half:2 * half], 0)]
        # two independent means of `half` renders differ by twice the error of one, which is
        # N / half times the full reference's own error
        floor = float(metrics.relmse(halves[0], halves[1])) * half / (2 * len(parts))
        rep.text(f"Reference floor: relMSE between two independent halves of the reference "
                 f"({half * a.ref_spp} spp each) x {half}/{2 * len(parts)} = **{floor:.3g}**, "
                 "the reference's own share of every relMSE below.")
    curves, images, methods = {"none": []}, {}, None
    with Progress(len(spps), "convergence") as bar:
        for spp in spps:
            frame, _ = common.render_cached(a.scene, spp=spp, size=hw, seed=0, cache=a.cache)
            if methods is None:
                methods = P.ours(frame, P.QUICK_OURS if a.quick else None)
                peers = [n for n in P.available() if n.startswith("oidn")]
            fj = jax.device_put(frame)
            outs = {"none": np.asarray(frame.color)}
            for name, d in methods.items():
                outs[name] = np.asarray(common.denoise_color()(d, fj))
            for name in peers:
                outs[name] = np.asarray(P.runner(name, frame)())
            for name, out in outs.items():
                curves.setdefault(name, []).append(float(metrics.relmse(out, ref)))
            images[spp] = outs
            bar.update(1)
    at4 = spps.index(min(4, spps[-1]))
    ours_names = list(methods)
    best = min(ours_names, key=lambda n: curves[n][at4])
    rows = [{"spp": s, **{n: curves[n][i] for n in curves}} for i, s in enumerate(spps)]
    rep.table(rows, ["spp"] + list(curves))
    target = curves[best][at4]
    eq, extrap = equivalent_spp(spps, curves["none"], target)
    lines = [f"Best of our methods at {spps[at4]} spp: **{best}**, relMSE {target:.4g} "
             f"(noisy: {curves['none'][at4]:.4g}). The noisy render reaches that relMSE at "
             f"**{eq:.0f} spp**" + (" (extrapolated beyond the measured range from the last "
                                    "point at the Monte Carlo rate 1/spp)" if extrap else "")
             + f", {eq / spps[at4]:.0f}x the samples."]
    for n in peers:
        e, x = equivalent_spp(spps, curves["none"], curves[n][at4])
        lines.append(f"{n} at {spps[at4]} spp: relMSE {curves[n][at4]:.4g}, equivalent to "
                     f"{e:.0f} noisy spp" + (" (extrapolated)" if x else "") + ".")
    still = [n for n in curves if n != "none"
             and abs(curves[n][0] / curves["none"][0] - 1) < 1e-3]
    if still:
        lines.append(f"{', '.join(still)} leave(s) the {spps[0]} spp frame (nearly) unchanged "
                     f"(relMSE within 0.1% of the noisy one): the "
                     "tracer's variance of a single sample is 0, and variance-guided weights "
                     "then stop every tap.")
    rep.text(*lines)

    fig, ax = common.figure(figsize=(6.4, 4.6))
    for n, c in curves.items():
        bold = n in ("none", best)
        ax.plot(spps, c, "-o" if bold else "-", lw=2.2 if bold else 0.9, ms=3,
                alpha=1 if bold else 0.55, label=n if n != "none" else "noisy (no filter)")
    ax.axhline(target, color="gray", ls=":", lw=1)
    if math.isfinite(eq):
        ax.axvline(eq, color="gray", ls=":", lw=1)
        ax.annotate(f"noisy = {best}@{spps[at4]} at {eq:.0f} spp", (eq, target), fontsize=7,
                    xytext=(4, 6), textcoords="offset points")
    ax.set(xscale="log", yscale="log", xlabel="samples per pixel", ylabel="relMSE",
           title=f"{a.scene} {a.size}x{a.size}, reference {ref_total} spp")
    ax.set_xscale("log", base=2)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    common.save_figure(fig, a.out / "convergence.png")
    rep.image(a.out / "convergence.png", "relMSE against spp")

    shown = [s for s in spps if s in (1, 4, 16, 64, 256, 1024)] or spps
    fig, axes = common.figure(2, len(shown) + 1, figsize=(1.9 * (len(shown) + 1), 4.1),
                              squeeze=False)
    for j, s in enumerate(shown):
        for i, n in enumerate(("none", best)):
            ax = axes[i][j]
            ax.imshow(to_png8(images[s][n]), interpolation="nearest")
            ax.set_title(f"{'noisy' if n == 'none' else n} {s} spp", fontsize=7)
    for i in range(2):
        axes[i][-1].imshow(to_png8(ref), interpolation="nearest")
        axes[i][-1].set_title(f"reference {ref_total} spp", fontsize=7)
    for ax in axes.ravel():
        ax.axis("off")
    common.save_figure(fig, a.out / "convergence_images.png")
    rep.image(a.out / "convergence_images.png", "noisy and denoised frames against the reference")
    print(rep.write().read_text())
    return curves


if __name__ == "__main__":
    main()
