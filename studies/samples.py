"""Denoising samples against denoising pixels, on the built-in scenes (never trained on).

For cornell, whiteroom and thin at 4 and 8 spp (seed 0, rendered with per-sample output,
whose pixel buffers are those of the plain render, bit for bit): relMSE and PSNR against the
1024-spp reference (seed 1000) of the noisy image, the shipped layer-embedding model, a pixel
baseline trained on the same data for the same time (the K = 1 design run: one layer, the
same per-sample embedding and kernel predictor, so a pixel kernel predictor of similar size;
``--runs``, with the K = 2 run of the same time; skipped when absent), the shipped KPCN (pixel buffers, trained on other data
for longer: context), and Intel Open Image Denoise with albedo and normal (pyoidn, skipped
when absent). Writes ``samples.md``, ``samples.csv`` and ``samples_thin.png`` (crops of thin).

    nice -n 10 python -m studies.samples
"""

from __future__ import annotations

import importlib.util

import numpy as np

from jaxdenoise import registry
from jaxdenoise.frame import frame_from_render
from jaxdenoise.metrics import psnr, relmse
from jaxdenoise.tonemap import to_png8
from studies import common

# the design runs of equal time (studies/results/layer_embedding_training.md): the pixel
# baseline (K = 1) and the layer model (K = 2) trained on the same data for the same minutes
RUNS = ("pixel_k1=out/layer_runs/k1ks3.jdn", "layers_k2_same_time=out/layer_runs/ks3.jdn")


def _oidn(frame):
    import pyoidn

    color = np.ascontiguousarray(np.maximum(np.asarray(frame.color, np.float32), 0))
    alb = np.ascontiguousarray(np.clip(frame.albedo, 0, 1), np.float32)
    nrm = np.ascontiguousarray(frame.normal, np.float32)
    return pyoidn.denoise(color, alb, nrm, hdr=True, quality="high")


def methods(model, runs):
    """name -> frame -> (H, W, 3) colour, of the methods this study compares that are here
    (``runs``: "name=path" of further model files, skipped when absent)."""
    from pathlib import Path

    run = common.denoise_color()
    out = {"layer_embedding": (lambda f, d=registry.load(model): run(d, f))}
    for item in runs:
        name, path = item.split("=", 1)
        if Path(path).is_file():
            out[name] = lambda f, d=registry.load(path): run(d, f)
    out["kpcn"] = lambda f, d=registry.load("kpcn"): run(d, f._replace(samples=None))
    if importlib.util.find_spec("pyoidn") is not None:
        out["oidn_aux"] = _oidn
    return out


def evaluate(model, runs, scenes=("cornell", "whiteroom", "thin"), spps=(4, 8),
             size=128, ref_spp=1024, cache=None):
    """(rows of relMSE and PSNR per scene, spp and method; {spp: images of thin})."""
    import tracer

    fns = methods(model, runs)
    rows, thin = [], {}
    for scene in scenes:
        ref = np.asarray(common.render_cached(scene, spp=ref_spp, size=(size, size), seed=1000,
                                              cache=cache)[0].color)
        for spp in spps:
            frame = frame_from_render(tracer.render(scene, spp=spp, seed=0, width=size,
                                                    height=size, samples=True, quiet=True))
            frame = frame._replace(objectid=None, motion=None)
            images = {"noisy": np.asarray(frame.color)}
            images.update({n: np.asarray(fn(frame)) for n, fn in fns.items()})
            for n, img in images.items():
                rows.append({"scene": scene, "spp": spp, "method": n,
                             "relmse": float(relmse(img, ref)),
                             "psnr": float(psnr(img, ref))})
            if scene == "thin":
                thin[spp] = dict(images, reference=ref)
            print(", ".join(f"{r['method']} {r['relmse']:.4g}" for r in rows[-len(images):]),
                  f"({scene}, {spp} spp)", flush=True)
    return rows, thin


def crops_figure(thin: dict, path, box=(40, 104, 24, 88)):
    """A grid of crops of thin: rows spp, columns the images."""
    y0, y1, x0, x1 = box
    spps = sorted(thin)
    names = list(thin[spps[0]])
    fig, axes = common.figure(len(spps), len(names), figsize=(2 * len(names), 2.1 * len(spps)))
    axes = np.atleast_2d(axes)
    for i, spp in enumerate(spps):
        for j, n in enumerate(names):
            ax = axes[i, j]
            ax.imshow(to_png8(thin[spp][n][y0:y1, x0:x1]), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(n, fontsize=8)
            if j == 0:
                ax.set_ylabel(f"{spp} spp", fontsize=8)
    return common.save_figure(fig, path)


def main(argv=None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--model", default=str(registry.shipped_path("layer_embedding")))
    p.add_argument("--runs", nargs="*", default=list(RUNS), help="further model files to "
                   "compare, as name=path (default: the equal-time K = 1 and K = 2 runs)")
    p.add_argument("--size", type=int, default=128)
    a = p.parse_args(argv)
    size = 32 if a.quick else a.size
    rows, thin = evaluate(a.model, a.runs, size=size, ref_spp=64 if a.quick else 1024,
                          cache=a.cache)
    from pathlib import Path

    absent = [r for r in a.runs if not Path(r.split("=", 1)[1]).is_file()]
    rep = common.Report("samples", a.out, {"size": size, "spps": "4, 8", "reference spp": 1024,
                                           "model": a.model,
                                           "runs": " ".join(r for r in a.runs if r not in absent)},
                        title="Denoising samples (layer embeddings) against denoising pixels")
    if absent:
        rep.text("Left out, their files not found: " + ", ".join(absent) + ".")
    names = list(dict.fromkeys(r["method"] for r in rows))
    wide = []
    for scene, spp in dict.fromkeys((r["scene"], r["spp"]) for r in rows):
        got = {r["method"]: r for r in rows if r["scene"] == scene and r["spp"] == spp}
        wide.append({"scene": scene, "spp": spp,
                     **{n: got[n]["relmse"] for n in names if n in got},
                     **{f"psnr_{n}": got[n]["psnr"] for n in names if n in got}})
    rep.text("relMSE (lower is better) and PSNR (dB) against the reference:")
    rep.table(wide, ["scene", "spp"] + names + [f"psnr_{n}" for n in names])
    png = crops_figure(thin, a.out / "samples_thin.png", box=(0, size, 0, size) if a.quick
                       else (40, 104, 24, 88))
    rep.image(png, "crops of thin")
    print(rep.write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
