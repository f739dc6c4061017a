"""Mitsuba 3 renders of ``cornell`` for comparison (optional: needs the ``peers`` extra).

Mitsuba's own ``cornell_box()`` dictionary, with our settings swapped in: box reconstruction
filter (ours), the given size, spp, seed and max depth, and the ``scalar_rgb`` variant (the
llvm variants crash on the project's machines).
"""

from __future__ import annotations

import time

import numpy as np


def mitsuba_cornell(*, width: int, height: int, spp: int, max_depth: int = 5, rr_depth: int = 5,
                    seed: int = 0, threads: int = 2,
                    timings: dict | None = None) -> tuple[np.ndarray, float]:
    """(image (H, W, 3) float32 linear RGB, seconds of ``mi.render``) of Mitsuba's Cornell box;
    ``timings``, if given, also gets "cpu_seconds": the process CPU time (all of Mitsuba's
    threads) of ``mi.render`` alone, without the scene's loading."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    mi.set_log_level(mi.LogLevel.Warn)
    dr.set_thread_count(threads)  # the render pool of the scalar variants
    d = mi.cornell_box()
    d["integrator"] = {"type": "path", "max_depth": max_depth, "rr_depth": rr_depth}
    d["sensor"]["film"].update(width=width, height=height, rfilter={"type": "box"})
    d["sensor"]["sampler"] = {"type": "independent", "sample_count": spp}
    scene = mi.load_dict(d)
    t0, c0 = time.perf_counter(), time.process_time()
    img = mi.render(scene, spp=spp, seed=seed)
    seconds = time.perf_counter() - t0
    if timings is not None:
        timings.update(seconds=seconds, cpu_seconds=time.process_time() - c0)
    return np.asarray(img, np.float32)[..., :3], seconds
