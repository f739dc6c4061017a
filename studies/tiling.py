"""Peak memory and wall time of denoising a large frame whole and by tiles (``jaxdenoise.tiles``).

Each configuration runs in a fresh Python process, which builds the frame, denoises it twice
through ``jaxdenoise.api.run`` (the first call includes compilation) and reports its peak
resident memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) and its peak before
denoising (imports, the shipped model and the frame: the floor every configuration shares).
The frame is a tracer render (cornell, 128 x 128, 4 spp, cached under ``studies/cache``)
enlarged by pixel repetition to the requested size, so every buffer has a render's values.
The tiled colour is compared with the untiled one (max relative difference, relMSE).

    nice -n 10 python -m studies.tiling [--size 2048] [--method kpcn] [--tiles 0,256,512]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from studies import common

LIMIT_GB = 4.0


def big_frame(size: int, cache=None):
    """The cornell render at 128 x 128, every buffer enlarged to size x size (size a multiple
    of 128) by repeating pixels."""
    frame, _ = common.render_cached("cornell", spp=4, size=(128, 128), seed=0, cache=cache)
    k = size // 128
    grow = lambda a: a if a is None or np.ndim(a) != 3 else np.repeat(np.repeat(a, k, 0), k, 1)
    return type(frame)(*(grow(a) for a in frame))


def child(size: int, method: str, tile: int, out: str, cache) -> dict:
    """One measurement in this (fresh) process; writes the colour to ``out`` (.npy)."""
    import resource

    from jaxdenoise import api, tiles

    frame = big_frame(size, cache)
    name, denoiser = api.prepare(frame, None if method == "default" else method)
    frame, _ = api.complete(frame, denoiser, tile)
    floor = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        color = api.run(denoiser, frame, tile).color
        times.append(time.perf_counter() - t0)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    np.save(out, color)
    return {"method": name, "tile": tile, "plan": tiles.plan(denoiser, frame.shape, tile)[1],
            "reach": denoiser.reach, "floor_gb": floor, "peak_gb": peak,
            "first_s": times[0], "second_s": times[1]}


def main(argv=None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--size", type=int, default=2048, help="frame side (a multiple of 128)")
    p.add_argument("--method", default="default", help="method (default: the best one the "
                   "frame allows)")
    p.add_argument("--tiles", default="0,256,512", help="tile sides to measure (0: untiled)")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--child-out", default="")
    a = p.parse_args(argv)
    if a.child is not None:
        print(json.dumps(child(a.size, a.method, a.child, a.child_out, a.cache)))
        return 0
    rep = common.Report("tiling", a.out, {"size": f"{a.size}x{a.size}", "method": a.method,
                                          "tiles": a.tiles},
                        title="Denoising by tiles: peak memory and time")
    big_frame(a.size, a.cache)  # render the cache entry once, outside the measurements
    rows, colors = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for tile in [int(t) for t in a.tiles.split(",")]:
            out = str(Path(tmp) / f"tile{tile}.npy")
            cmd = [sys.executable, "-m", "studies.tiling", "--child", str(tile), "--child-out",
                   out, "--size", str(a.size), "--method", a.method]
            if a.cache:
                cmd += ["--cache", str(a.cache)]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                print(res.stderr[-3000:], file=sys.stderr)
                rows.append({"tile": tile, "plan": f"failed (exit {res.returncode})"})
                continue
            row = json.loads(res.stdout.strip().splitlines()[-1])
            colors[tile] = np.load(out)
            rows.append(row)
            print(row, flush=True)
        base = colors.get(0)
        for r in rows:
            c = colors.get(r["tile"])
            if base is not None and c is not None:
                r["max_rel_diff"] = float(np.max(np.abs(c - base) / (np.abs(base) + 1e-3)))
                r["relmse_vs_untiled"] = float(np.mean((c - base) ** 2 / (base ** 2 + 0.01)))
    rep.text(f"Frame: cornell 128x128 at 4 spp, pixels repeated to {a.size}x{a.size}. "
             "`peak_gb`: ru_maxrss of a fresh process that built the frame and denoised it "
             "twice; `floor_gb`: its peak before denoising (imports, model, frame). `first_s` "
             "includes compilation. The machine was shared with other jobs (a training run "
             "among them), so times are inflated and only their ratios within this run count; "
             f"the target is a peak of at most {LIMIT_GB:g} GB.")
    rep.table(rows, ["method", "tile", "plan", "reach", "floor_gb", "peak_gb", "first_s",
                     "second_s", "max_rel_diff", "relmse_vs_untiled"])
    print(rep.write())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
