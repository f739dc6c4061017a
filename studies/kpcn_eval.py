"""KPCN against the other denoisers on the tracer's built-in scenes (never trained on).

For each scene (cornell, whiteroom, thin) at 128 x 128 and each spp (1, 4, 16): relMSE against
the 1024-spp reference (seed 1000) of the noisy render (seed 0), every classical registry
method at its default parameters (the best one per row is reported as "best classical"), the
MLP (when shipped), KPCN, and Intel Open Image Denoise with albedo + normal (pyoidn, skipped
when absent). Then the inference time of KPCN (on the tracer's frame, and on the same frame
without the direct/indirect split, as other renderers' files come) and OIDN on a 512 x 512
frame: medians of 5 runs
after a warm-up, KPCN's compile time apart. Renders are cached by ``studies.common``.

    nice -n 10 python -m studies.kpcn_eval [--model jaxdenoise/models/kpcn.jdn]
"""

from __future__ import annotations

import argparse
import importlib.util
import json

import numpy as np

from jaxdenoise import api, registry
from jaxdenoise.io import atomic_write_text
from jaxdenoise.memory import retain_freed_memory
from jaxdenoise.classical import NAMED
from jaxdenoise.metrics import relmse
from studies import common

CLASSICAL = ("gaussian", "bilateral", "joint_bilateral", "atrous", "svgf_spatial")


def _oidn(frame, quality="high"):
    import pyoidn
    color = np.ascontiguousarray(np.maximum(np.asarray(frame.color, np.float32), 0))
    alb = np.ascontiguousarray(np.clip(frame.albedo, 0, 1), np.float32)
    nrm = np.ascontiguousarray(frame.normal, np.float32)
    return lambda: pyoidn.denoise(color, alb, nrm, hdr=True, quality=quality)


def evaluate(model_path, scenes=("cornell", "whiteroom", "thin"), spps=(1, 4, 16), size=128,
             ref_spp=1024):
    run = common.denoise_color()
    kmodel = registry.load(model_path)
    have_oidn = importlib.util.find_spec("pyoidn") is not None
    denoisers = {n: NAMED[n]() for n in CLASSICAL}
    if "mlp" in registry.names():
        denoisers["mlp"] = registry.load("mlp")
    rows = []
    for scene in scenes:
        ref = np.asarray(common.render_cached(scene, spp=ref_spp, size=(size, size),
                                              seed=1000)[0].color)
        for spp in spps:
            frame = common.render_cached(scene, spp=spp, size=(size, size), seed=0)[0]
            frame = frame._replace(objectid=None, motion=None)
            err = lambda x: float(relmse(np.asarray(x), ref))  # noqa: E731
            row = {"scene": scene, "spp": spp, "noisy": err(frame.color)}
            for n, d in denoisers.items():
                row[n] = err(run(d, frame))
            best = min(CLASSICAL, key=lambda n: row[n])
            row["best_classical"], row["best_classical_name"] = row[best], best
            row["kpcn"] = err(run(kmodel, frame))
            if have_oidn:
                row["oidn_aux"] = err(_oidn(frame)())
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def timing(model_path, size=512):
    frame = common.render_cached("cornell", spp=1, size=(size, size), seed=0)[0]
    frame = frame._replace(objectid=None, motion=None)
    kmodel = registry.load(model_path)
    out = {"size": size}
    t = common.time_call(common.denoise_color(), kmodel, frame, repeats=5)
    out["kpcn_compile_s"], out["kpcn_median_s"] = t["compile_s"], t["median_s"]
    # as another renderer's file: no direct/indirect split (KPCN filters one image then)
    plain = frame._replace(direct=None, indirect=None, direct_variance=None,
                           indirect_variance=None)
    t = common.time_call(common.denoise_color(), kmodel, plain, repeats=5)
    out["kpcn_nosplit_compile_s"], out["kpcn_nosplit_median_s"] = t["compile_s"], t["median_s"]
    # as a Cycles file: no split and no variance, which the front door estimates first
    # (``api.complete``), timed with it
    bare, run = plain._replace(variance=None), common.denoise_color()
    t = common.time_call(lambda: run(kmodel, api.complete(bare, kmodel)[0]), repeats=5)
    out["kpcn_novar_compile_s"], out["kpcn_novar_median_s"] = t["compile_s"], t["median_s"]
    if importlib.util.find_spec("pyoidn") is not None:
        out["oidn_median_s"] = common.time_call(_oidn(frame), repeats=5)["median_s"]
        out["ratio_kpcn_over_oidn"] = out["kpcn_median_s"] / out["oidn_median_s"]
        out["ratio_kpcn_nosplit_over_oidn"] = out["kpcn_nosplit_median_s"] / out["oidn_median_s"]
        out["ratio_kpcn_novar_over_oidn"] = out["kpcn_novar_median_s"] / out["oidn_median_s"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m studies.kpcn_eval",
                                description="relMSE of KPCN, classical filters, MLP and OIDN on "
                                            "the built-in scenes, and 512x512 inference time.")
    p.add_argument("--model", default=str(registry.shipped_path("kpcn")))
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--no-timing", action="store_true")
    p.add_argument("--no-eval", action="store_true", help="only the timing")
    p.add_argument("--release-memory", action="store_true", help="leave glibc's allocator as "
                   "it is (default: jaxdenoise.memory.retain_freed_memory, as the command "
                   "line does)")
    p.add_argument("--json", default="", help="also write the results to this file")
    a = p.parse_args(argv)
    if not a.release_memory:
        retain_freed_memory()
    res = {"rows": [] if a.no_eval else evaluate(a.model, size=a.size)}
    if not a.no_timing:
        res["timing"] = timing(a.model)
        print(json.dumps(res["timing"]))
    cols = ["noisy", "best_classical", "mlp", "kpcn", "oidn_aux"]
    print("| scene | spp | " + " | ".join(cols) + " | best classical |")
    print("|---|---|" + "---|" * (len(cols) + 1))
    for r in res["rows"]:
        vals = " | ".join(f"{r[c]:.4g}" if c in r else "-" for c in cols)
        print(f"| {r['scene']} | {r['spp']} | {vals} | {r['best_classical_name']} |")
    if a.json:
        atomic_write_text(a.json, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
