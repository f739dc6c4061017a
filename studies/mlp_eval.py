"""Score a trained model on a scene and seeds it was not trained on, against the noisy input,
the filter at its default parameters and the same filter with globally fitted parameters
(``jaxdenoise.fit``, fitted on the model's own training renders: the one stored in the model's
meta by training, else fitted here on its built-in scenes); time it at 512x512.

    nice -n 10 python -m studies.mlp_eval --scene thin --spp 1,4,16 --seeds 7,8
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from jaxdenoise import registry
from jaxdenoise.io import atomic_write_text
from jaxdenoise.mlp import model as M
from jaxdenoise.mlp.train import render_examples
from jaxdenoise.timing import time_call
from studies import common

__all__ = ["default_filter", "score", "time_inference", "main"]


def _ints(text: str) -> list[int]:
    """'1,4,16' -> [1, 4, 16]."""
    return [int(v) for v in text.split(",") if v]


def default_filter(model: M.MLP):
    """The model's filter (its class and static configuration) at the class's default
    parameters: the plain filter the network's predictions are compared with."""
    return model.filter.replace_parameters(**type(model.filter)().parameters())


def score(model: M.MLP, fitted: dict, examples) -> dict:
    """{spp: {"noisy", "default", "fitted", "mlp": mean relMSE over the examples of that spp}};
    ``fitted``: global parameters of the model's filter."""
    from jaxdenoise.metrics import relmse
    run = common.denoise_color()
    plain = default_filter(model)
    tuned = model.filter.replace_parameters(**fitted)
    rows: dict = {}
    for e in examples:
        out = {"noisy": e.frame.color, "default": run(plain, e.frame),
               "fitted": run(tuned, e.frame), "mlp": run(model, e.frame)}
        for k, v in out.items():
            rows.setdefault(e.spp, {}).setdefault(k, []).append(float(relmse(v, e.reference)))
    return {p: {k: float(np.mean(v)) for k, v in r.items()} for p, r in sorted(rows.items())}


def time_inference(model: M.MLP, frame, repeats: int = 5) -> dict:
    """Seconds of the plain filter (default parameters) and of the MLP filter (features, network
    and filter) on ``frame``: compile time apart, then the median of ``repeats`` runs."""
    run = common.denoise_color()
    p, m = (time_call(run, d, frame, repeats=repeats) for d in (default_filter(model), model))
    return {"plain_compile_s": p["compile_s"], "plain_median_s": p["median_s"],
            "mlp_compile_s": m["compile_s"], "mlp_median_s": m["median_s"],
            "ratio_mlp_over_plain": m["median_s"] / p["median_s"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m studies.mlp_eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(registry.shipped_path("mlp")))
    p.add_argument("--scene", default="thin", help="a scene the model was not trained on")
    p.add_argument("--spp", default="1,4,16")
    p.add_argument("--seeds", default="7,8", help="render seeds (not the training seeds)")
    p.add_argument("--fit-steps", type=int, default=40, help="L-BFGS steps of the global fit")
    p.add_argument("--fitted", default="", help="result.json of an earlier run on the same "
                   "training renders: reuse its globally fitted parameters instead of fitting")
    p.add_argument("--time-size", type=int, default=512, help="side of the timing frame (0: skip)")
    p.add_argument("--out", default="out/mlp_eval", help="folder for the table, JSON and PNG")
    p.add_argument("--cache", default="out/mlp_data")
    a = p.parse_args(argv)
    from jaxdenoise.fit import fit
    from jaxdenoise.mlp.visualise import write_parameter_png

    model, meta = registry.load_file(a.model)
    if a.scene in meta.get("scenes", []):
        raise SystemExit(f"{a.scene!r} is one of the model's training scenes {meta['scenes']}")
    size, ref_spp = meta["size"], meta["ref_spp"]
    t0 = time.perf_counter()
    if a.fitted:  # the global fit depends only on the training renders: reuse an earlier one
        with open(a.fitted) as f:
            fitted = {k: np.asarray(v, np.float32) for k, v in json.load(f)["fitted_params"].items()}
    elif meta.get("global_fit"):  # fitted by training on all its renders (the model's start)
        fitted = {k: np.asarray(v, np.float32) for k, v in meta["global_fit"].items()}
    else:
        train = render_examples(meta["scenes"], meta["spp"], meta["seeds"], size=size,
                                ref_spp=ref_spp, cache_dir=a.cache)
        fitted = fit(default_filter(model), [e.frame for e in train],
                     [e.reference for e in train], parameterisation="global",
                     max_steps=a.fit_steps, quiet=False).params
    fit_s = time.perf_counter() - t0
    test = render_examples([a.scene], _ints(a.spp), _ints(a.seeds), size=size, ref_spp=ref_spp,
                           cache_dir=a.cache)
    table = score(model, fitted, test)
    os.makedirs(a.out, exist_ok=True)
    mid = [e for e in test if e.spp == sorted(table)[len(table) // 2]][0]
    caps = write_parameter_png(os.path.join(a.out, f"sigmas_{a.scene}_{mid.spp}spp.png"),
                               model, mid.frame)
    result = {"scene": a.scene, "seeds": _ints(a.seeds), "size": size, "ref_spp": ref_spp,
              "relmse": table, "fitted_params": {k: np.asarray(v).tolist()
                                                 for k, v in fitted.items()},
              "fit_seconds": round(fit_s, 1), "train_meta": meta, "png_tiles": caps}
    if a.time_size:
        import tracer
        from jaxdenoise.frame import frame_from_render
        big = frame_from_render(tracer.render(a.scene, spp=1, seed=0, width=a.time_size,
                                              height=a.time_size))
        result["timing"] = {"size": a.time_size, **time_inference(model, big)}
    lines = [f"held-out relMSE, scene {a.scene}, seeds {a.seeds}, {size}x{size}, "
             f"reference {ref_spp} spp", "", "| spp | noisy | default | fitted (global) | mlp |",
             "|---|---|---|---|---|"]
    lines += [f"| {s} | {r['noisy']:.4f} | {r['default']:.4f} | {r['fitted']:.4f} | "
              f"{r['mlp']:.4f} |" for s, r in table.items()]
    text = "\n".join(lines)
    print(text)
    print(json.dumps({k: result[k] for k in ("fitted_params", "fit_seconds", "timing")
                      if k in result}, indent=1))
    atomic_write_text(os.path.join(a.out, "result.md"), text + "\n")
    atomic_write_text(os.path.join(a.out, "result.json"), json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
