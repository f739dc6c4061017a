"""The layer-embedding design runs side by side: for each model file (a training run of
``python -m jaxdenoise.layer_embedding.train``), its configuration (K layers, embedding size,
kernel side, weights), its run (steps, seconds, best held-out crop relMSE, from the file's
meta) and its relMSE on the whole held-out images (procedural scenes 0-3 at 4 and 8 spp,
``jaxdenoise.layer_embedding.data``'s cache, against their 512-spp references). Writes
``layer_embedding_training.md`` / ``.csv``.

    nice -n 10 python -m studies.layer_embedding_runs out/layer_runs/k1.jdn out/layer_runs/k2.jdn ...
"""

from __future__ import annotations

import sys
import time

import numpy as np

from jaxdenoise import registry
from jaxdenoise.layer_embedding import data
from jaxdenoise.metrics import relmse
from studies import common


def held_out(model, scenes=(0, 1, 2, 3), spps=(4, 8), size=64, cache=data.CACHE) -> dict:
    """spp -> mean relMSE of ``model`` (None: the noisy images) over the held-out scenes'
    whole images."""
    run = common.denoise_color()
    pairs = data.load_pairs(list(scenes), size=size, spps=spps, cache_dir=cache, render=False,
                            quiet=True)
    out = lambda f: np.asarray(f.color if model is None else run(model, f))  # noqa: E731
    return {spp: float(np.mean([relmse(out(p.frame), p.reference)
                                for p in pairs if p.spp == spp])) for spp in spps}


def main(argv=None) -> int:
    p = common.parser(__doc__)
    p.add_argument("models", nargs="+", help="model files of the runs")
    p.add_argument("--note", default="", help="a paragraph to put above the table")
    a = p.parse_args(argv)
    rows, start = [], time.perf_counter()
    for path in a.models:
        model, meta = registry.load_file(path)
        cfg = model.config
        err = held_out(model)
        rows.append({"run": path.rsplit("/", 1)[-1].removesuffix(".jdn"), "K": cfg.layers,
                     "embedding": cfg.embedding, "kernel": cfg.kernels.k,
                     "weights": meta.get("weights"), "steps": meta["steps_run"],
                     "seconds": meta["train_seconds"], "best_step": meta["best_step"],
                     "val_crops_relmse": meta["val_relmse_best"],
                     "heldout_4spp": err[4], "heldout_8spp": err[8],
                     "command": f"`{meta['command']}`"})
        print(rows[-1], flush=True)
    noisy = held_out(None)
    rows.append({"run": "noisy input", "heldout_4spp": noisy[4], "heldout_8spp": noisy[8]})
    rep = common.Report("layer_embedding_training", a.out, {"runs": len(rows)},
                        title="Layer-embedding denoiser: design runs and the shipped model",
                        command="python -m studies.layer_embedding_runs " + " ".join(
                            sys.argv[1:] if argv is None else argv))
    rep.start = start
    if a.note:
        rep.text(a.note)
    rep.table(rows, list(rows[0]))
    print(rep.write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
