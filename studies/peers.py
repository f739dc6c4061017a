"""Peers: Intel Open Image Denoise, OpenCV's joint bilateral and scikit-image's bilateral on the
same tracer frames as our methods, relMSE and time side by side.

    nice -n 10 python -m studies.peers [--size 128] [--spp 4 16] [--quick]

Every peer is optional (the ``peers`` extra plus scikit-image) and is skipped, with a line in
the results saying so, when its package is absent. OIDN is run on the raw HDR colour (it needs
pixel-independent noise, which the tracer's box pixel filter gives), colour only and with
albedo + normal. OpenCV and scikit-image filter the albedo-demodulated colour
(``jaxdenoise.pipeline.demodulate``), as our classical methods do, so the comparison is of the
filters and not of demodulation. Times: median of ``--repeats`` runs after a warm-up; our
methods' compile time is shown apart. The reference is the same scene at ``--ref-spp``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from studies import common

# name -> (package that provides it, one-line description)
PEERS = {
    "oidn": ("pyoidn", "Intel Open Image Denoise (RT, HDR), colour only"),
    "oidn_aux": ("pyoidn", "Intel Open Image Denoise (RT, HDR) with albedo + normal"),
    "opencv_jbf": ("opencv-contrib-python-headless",
                   "OpenCV ximgproc.jointBilateralFilter (d 11, sigma_space 2, guide: albedo, "
                   "sigma_color 0.05) of the demodulated colour"),
    "skimage_bilateral": ("scikit-image", "scikit-image restoration.denoise_bilateral of the "
                                          "demodulated colour"),
}


def _demod(frame):
    from jaxdenoise.pipeline import demodulate
    c = np.asarray(frame.color, np.float32)
    if frame.albedo is None:
        return c, lambda x: x
    a = np.asarray(frame.albedo, np.float32)
    from jaxdenoise.pipeline import remodulate
    illum, _ = demodulate(c, a)
    return np.asarray(illum), lambda x: np.asarray(remodulate(x, a))


def _oidn(frame, aux: bool):
    import pyoidn
    color = np.ascontiguousarray(np.maximum(np.asarray(frame.color, np.float32), 0))
    extra = {}
    if aux:
        extra = {"albedo": np.ascontiguousarray(np.clip(frame.albedo, 0, 1), np.float32),
                 "normal": np.ascontiguousarray(frame.normal, np.float32)}
    return lambda: pyoidn.denoise(color, hdr=True, **extra)


def _opencv(frame):
    import cv2
    illum, remod = _demod(frame)
    # The albedo guide (material edges, emitters apart) was chosen over the normal (which lets
    # the light bleed into the ceiling: relMSE 1.2 against 0.009 on cornell 4 spp 128x128) in a
    # small sweep; OpenCV takes one 3-channel guide.
    guide = np.ascontiguousarray(np.clip(frame.albedo, 0, 1), np.float32)
    src = np.ascontiguousarray(illum)
    return lambda: remod(cv2.ximgproc.jointBilateralFilter(guide, src, 11, 0.05, 2.0))


def _skimage(frame):
    from skimage.restoration import denoise_bilateral
    illum, remod = _demod(frame)
    src = np.maximum(illum, 0).astype(np.float64)
    return lambda: remod(denoise_bilateral(src, win_size=7, sigma_color=0.5, sigma_spatial=1.5,
                                           channel_axis=-1).astype(np.float32))


_MAKERS = {"oidn": lambda f: _oidn(f, False), "oidn_aux": lambda f: _oidn(f, True),
           "opencv_jbf": _opencv, "skimage_bilateral": _skimage}


def available() -> dict[str, str]:
    """name -> description of the peers whose package is installed."""
    import importlib.util
    mods = {"pyoidn": "pyoidn", "opencv-contrib-python-headless": "cv2",
            "scikit-image": "skimage"}
    return {n: d for n, (pkg, d) in PEERS.items() if importlib.util.find_spec(mods[pkg])}


def runner(name: str, frame) -> Callable[[], np.ndarray]:
    """A no-argument callable denoising ``frame`` with peer ``name`` (inputs prepared once)."""
    return _MAKERS[name](frame)


QUICK_OURS = ("gaussian", "bilateral")


def ours(frame, names=None):
    """name -> denoiser: the classical filters at their defaults and the shipped models (the
    MLP and KPCN, when they ship) that ``frame`` has the buffers for; ``names`` keeps only
    those. Run them with ``common.denoise_color()(denoiser, frame)``."""
    from jaxdenoise import registry
    from jaxdenoise.classical import NAMED

    found = {n: cls() for n, cls in NAMED.items()}
    for name in ("mlp", "kpcn"):
        try:
            if name in registry.names():
                found[name] = registry.load(name)
        except Exception:  # a broken optional model must not stop the peers table
            pass
    return {n: d for n, d in found.items()
            if all(getattr(frame, k) is not None for k in d.needs)
            and (names is None or n in names)}


def main(argv=None):
    import jax

    from jaxdenoise import metrics
    from jaxdenoise.progress import Progress

    p = common.parser(__doc__)
    p.add_argument("--scenes", nargs="+", default=["cornell", "whiteroom", "thin"])
    p.add_argument("--size", type=int, default=128, help="image side (default %(default)s)")
    p.add_argument("--spp", type=int, nargs="+", default=[4, 16])
    p.add_argument("--ref-spp", type=int, default=1024)
    a = p.parse_args(argv)
    if a.quick:
        a.scenes, a.size, a.spp, a.ref_spp, a.repeats = ["cornell"], 16, [2], 16, 1
    have = available()
    rep = common.Report("peers", a.out, {"scenes": " ".join(a.scenes),
                                         "size": f"{a.size}x{a.size}", "spp": a.spp,
                                         "reference spp": a.ref_spp, "repeats": a.repeats},
                        title="Peers: OIDN, OpenCV and scikit-image against ours")
    missing = [f"{n} ({PEERS[n][0]})" for n in PEERS if n not in have]
    rep.text("Peers: " + "; ".join(f"**{n}**: {d}" for n, d in have.items())
             + ("." if not missing else ". Skipped (not installed): " + ", ".join(missing) + "."))
    rows, denoisers, compiled = [], None, {}
    size = (a.size, a.size)
    jobs = [(s, spp) for s in a.scenes for spp in a.spp]
    with Progress(len(jobs), "peers") as bar:
        for scene, spp in jobs:
            ref, _ = common.render_cached(scene, spp=a.ref_spp, size=size, seed=1000,
                                          cache=a.cache)
            frame, _ = common.render_cached(scene, spp=spp, size=size, seed=0, cache=a.cache)
            ref = np.asarray(ref.color)
            fj = jax.device_put(frame)
            # every tracer frame has the same buffers and size: compile once per method
            denoisers = denoisers or ours(frame, QUICK_OURS if a.quick else None)
            entries = [("ours", n, compiled.get(n, common.denoise_color()), d)
                       for n, d in denoisers.items()]
            entries += [("peer", n, runner(n, frame), None) for n in have]
            entries.insert(0, ("-", "none", lambda: np.asarray(frame.color), None))
            for who, name, fn, d in entries:
                if d is not None:
                    warm = name in compiled
                    t = common.time_call(fn, d, fj, repeats=a.repeats, warmup=0 if warm else 1)
                    compiled[name] = t["compiled"]
                    if warm:
                        t["compile_s"] = rows[[r["method"] for r in rows].index(name)][
                            "compile_s"]
                else:
                    t = common.time_call(fn, repeats=a.repeats)
                out = np.asarray(t["result"], np.float32)
                rows.append({"scene": scene, "spp": spp, "who": who, "method": name,
                             "relmse": float(metrics.relmse(out, ref)),
                             "psnr_db": float(metrics.psnr(out, ref)),
                             "time_ms": 1e3 * t["median_s"], "compile_s": t["compile_s"]})
            bar.update(1)
    rep.table(rows, ["scene", "spp", "who", "method", "relmse", "psnr_db", "time_ms",
                     "compile_s"])
    rep.text(summary(rows))
    print(rep.write().read_text())
    return rows


def summary(rows) -> str:
    """One line per (scene, spp): our best method against the best peer, relMSE and time."""
    lines = []
    for key in dict.fromkeys((r["scene"], r["spp"]) for r in rows):
        sub = [r for r in rows if (r["scene"], r["spp"]) == key]
        best = {w: min((r for r in sub if r["who"] == w), key=lambda r: r["relmse"], default=None)
                for w in ("ours", "peer")}
        if best["ours"] and best["peer"]:
            o, q = best["ours"], best["peer"]
            lines.append(f"- {key[0]} {key[1]} spp: best of ours {o['method']} relMSE "
                         f"{o['relmse']:.4g} in {o['time_ms']:.1f} ms; best peer {q['method']} "
                         f"relMSE {q['relmse']:.4g} in {q['time_ms']:.1f} ms (error ratio "
                         f"ours/peer {o['relmse'] / q['relmse']:.2f}).")
    return "\n".join(lines) or "No peer installed: only our methods are shown."


if __name__ == "__main__":
    main()
