"""ReSTIR GI on the tracer's frames: the paths' first bounces as initial samples.

Glue between the path tracer and ``restir_gi``: the frame's paths are traced with their first
bounce recorded (``integrator.trace(record=...)``; ``tracer.render`` does it on its own
pipelines, ``trace_samples`` on processes forked for it, writing into shared memory: each
path's result depends only on its key, so the split changes nothing), turned into
``restir_gi.Samples`` (L = indirect / w1) and resampled by a ``restir_gi.ReSTIRGI`` state.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from .integrator import trace
from .many_lights import KeyedRNG, gbuffer, visibility
from .restir_gi import ReSTIRGI, Samples
from .rng import path_keys
from .workers import RECORD_FIELDS, record_store

__all__ = ["GI_MODES", "first_vertex_gi", "first_vertices", "trace_samples", "samples_of"]


def parallel_rows(work, n: int, workers: int = 2) -> None:
    """Run ``work(lo, hi)`` on ``workers`` contiguous row ranges of [0, n), each range in a
    forked child (the last in this process); ``work`` writes its results into shared arrays
    (``workers.record_store``). Results do not depend on ``workers`` when each row's result depends
    only on the row (the tracer's counter-based keys)."""
    edges = np.linspace(0, n, workers + 1).astype(int)
    pids = []
    for lo, hi in zip(edges[:-2], edges[1:-1]):
        pid = os.fork()
        if pid == 0:  # child
            code = 0
            try:
                work(lo, hi)
            except BaseException:  # noqa: BLE001 (reported by the exit status)
                code = 1
            os._exit(code)
        pids.append(pid)
    work(edges[-2], edges[-1])
    failed = [pid for pid in pids if os.waitpid(pid, 0)[1] != 0]
    if failed:
        raise RuntimeError(f"ReSTIR GI: {len(failed)} of {len(pids)} tracing children failed")


GI_MODES = ("path", "restir")  # ``render(gi=...)``: path tracing, or ReSTIR GI

# random-number counters of ReSTIR GI's reuse (apart from ReSTIR DI's, from 2^20 on)
_DIM_GI = 1 << 21


def trace_samples(scene, camera, pixels: np.ndarray, samples: np.ndarray, *, seed: int,
                  width: int, height: int, max_depth: int, rr_depth: int,
                  workers: int = 2, lights=None) -> dict:
    """The path tracer's paths (pixel, sample) with their first bounce recorded
    (``integrator.trace(record=...)``), traced on ``workers`` forked processes.

    Returns a ``workers.record_store``: dict of (C, N) / (N,) arrays: channels (14, N) the
    path outputs (PATH_CHANNELS rows: direct, indirect radiance first), and the record's w1,
    pdf1, xs, prim1, ok1, emit0, front0. ``lights``: as ``trace``'s (None: the scene's).
    """
    n = len(pixels)
    out = record_store(n)
    scene.embree(), scene.occluders(), scene.walls()  # BVHs built before any fork

    def work(lo: int, hi: int) -> None:
        if hi <= lo:
            return
        rec = {}
        res = trace(scene, camera, pixels[lo:hi], samples[lo:hi], seed=seed, width=width,
                    height=height, max_depth=max_depth, rr_depth=rr_depth, record=rec,
                    lights=lights)
        rec["channels"] = res.channels
        for name, _, _ in RECORD_FIELDS:
            out[name][..., lo:hi] = rec[name]

    parallel_rows(work, n, workers)
    return out


def samples_of(scene, traced: dict) -> Samples:
    """The initial ReSTIR GI samples of traced paths: L = indirect / w1 (the radiance
    reflected at the second vertex: the path tracer's indirect estimate without the first
    vertex's throughput)."""
    w1, ok = traced["w1"], traced["ok1"]
    known = (w1 > 0).all(axis=0)
    indirect = traced["channels"][3:6]
    L = np.where(w1 > 0, indirect / np.where(w1 > 0, w1, 1.0), 0.0).astype(np.float32)
    prim = np.maximum(traced["prim1"], 0)
    ns = np.ascontiguousarray(scene.normals[prim].T, np.float32)
    reusable = ok & known & ~scene.glossy[prim]
    return Samples(traced["xs"], ns, L, traced["pdf1"].astype(np.float64), ok.copy(), reusable)


def first_vertices(scene, camera, spp: int, *, seed: int, width: int, height: int):
    """The ``restir.ShadingPoints`` of the first vertices of a frame's spp * H * W paths
    (chain-major: index = sample * H * W + pixel), ReSTIR GI's points."""
    npix = width * height
    return gbuffer(scene, camera, np.tile(np.arange(npix), spp), np.repeat(np.arange(spp), npix),
                   seed=seed, width=width, height=height)


def first_vertex_gi(scene, frame: int, *, spp: int, seed: int, width: int, height: int,
                    max_depth: int, rr_depth: int, state: Optional[ReSTIRGI],
                    jitter: bool = False, workers: int = 2, lights=None,
                    traced: Optional[dict] = None, pts=None) -> dict:
    """Direct and indirect light at the first vertex of every path of a frame.

    Traces the frame's paths (the integrator's keys: path (pixel, sample) is the render's),
    then ReSTIR GI (``state``; None: none, the path tracer's own indirect estimate);
    ``lights``: the light selection of ``trace`` (None: the scene's). ``traced``: the paths
    traced already (``trace_samples``'s dict, e.g. a render's ``workers.record_store``,
    owned by the caller from then on); ``pts``: their ``first_vertices``, if made already.
    Returns dict direct0, indirect0 (spp, H*W, 3): the first vertex's direct light (NEE and
    MIS-weighted emission, without the emission seen directly) and its indirect light, and
    pt_indirect (spp, H*W, 3), the path tracer's indirect estimate of the same paths.
    """
    npix = width * height
    pix = np.tile(np.arange(npix), spp)
    smp = np.repeat(np.arange(spp), npix)
    cam = scene.camera(frame, jitter)
    if traced is None:
        traced = trace_samples(scene, cam, pix, smp, seed=seed, width=width, height=height,
                               max_depth=max_depth, rr_depth=rr_depth, workers=workers,
                               lights=lights)
    direct0 = (traced["channels"][0:3] - traced["emit0"]).T.reshape(spp, npix, 3)
    pt = traced["channels"][3:6].T.reshape(spp, npix, 3).astype(np.float64)
    if state is None:
        return {"direct0": direct0, "indirect0": pt, "pt_indirect": pt}
    if pts is None:
        pts = first_vertices(scene, cam, spp, seed=seed, width=width, height=height)
    motion = None
    if frame > 0:
        prev = scene.camera(frame - 1, jitter).project(pts.p, width, height)
        motion = prev - np.stack([pix % width + 0.5, pix // width + 0.5], axis=1)
    keys = path_keys(seed, pix, smp.astype(np.uint64) + (np.uint64(frame) << np.uint64(32)))
    est = state.frame(pts, samples_of(scene, traced), visibility(scene),
                      KeyedRNG(keys, _DIM_GI), motion)
    return {"direct0": direct0, "indirect0": est.T.reshape(spp, npix, 3), "pt_indirect": pt}
