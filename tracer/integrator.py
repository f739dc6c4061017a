"""Wavefront unidirectional path tracing with next-event estimation and MIS.

One call traces a batch of camera paths, bounce by bounce: all live rays of a bounce go to
Embree in one ``run`` call, all shadow rays in one occlusion query, and terminated paths are
compacted away once per bounce. The estimator is Mitsuba 3's ``path`` integrator (and
pbrt-v4's ``PathIntegrator``): at every vertex, emission weighted by the power heuristic
against the light-sampling pdf, one light sample weighted against the BSDF pdf, one BSDF sample
to continue, Russian roulette from vertex ``rr_depth`` on (Veach 1997, ch. 9; Pharr, Jakob and
Humphreys, PBR 4th ed., sec. 13.4).

Depth convention (Mitsuba's): vertex b = 0 is the camera ray's hit; ``max_depth`` counts
vertices, so 1 = emitters seen directly, 2 = direct light only, -1 = unbounded.

Random-number dimensions of path key k (``uniform2``, two numbers each): 0 = pixel jitter,
then per vertex b: 1 + 3b = light point, 2 + 3b = BSDF direction, 3 + 3b = (light choice,
roulette).

Path state is component-first (3, n) float32 (see ``sampling``); Embree gets (n, 3) copies.
Compaction uses ``np.take``, which is an order of magnitude faster than fancy indexing here.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .camera import Camera
from .lights import light_pdf, sample_light
from .materials import eval_bsdf, sample_bsdf
from .rng import path_keys, uniform2
from .sampling import dot, power_heuristic
from .scene import Scene

EPS = np.float32(2e-4)     # ray-origin offset along the normal, scene units
MISS_DEPTH = 1.0e4         # depth AOV of camera rays that hit nothing
_SHADOW_T = np.float32(1 - 1e-3)  # shadow rays stop just short of the light point
_SKIP = np.float32(-1)             # a negative length: Embree skips the shadow ray


class PathBatch(NamedTuple):
    """Per-path results of ``trace`` (N paths), component-first: direct, indirect: (3, N)
    radiance; albedo, normal: (3, N) at the first hit; depth, roughness: (1, N);
    embree_s: seconds spent inside Embree."""

    direct: np.ndarray
    indirect: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    roughness: np.ndarray
    embree_s: float


def _scatter_add(dst: np.ndarray, idx: np.ndarray, src: np.ndarray) -> None:
    """dst[:, idx] += src for unique idx, row by row (2-D fancy indexing is ~20x slower)."""
    for c in range(len(dst)):
        dst[c, idx] += src[c]


def _rows(v: np.ndarray) -> np.ndarray:
    """(3, n) -> contiguous (n, 3) float32, the layout Embree reads."""
    return np.stack((v[0], v[1], v[2]), axis=1)


def trace(scene: Scene, camera: Camera, pixels: np.ndarray, samples: np.ndarray, *, seed: int,
          width: int, height: int, max_depth: int, rr_depth: int, lights=None,
          direct0=None) -> PathBatch:
    """Trace one camera path per (pixel, sample) pair; pixels = y * width + x, both (N,) ints.

    ``lights`` replaces the scene's Lights (another selection pmf, e.g. uniform); ``direct0``
    (N, 3), if given, is the direct light reflected at the first vertex estimated by a
    many-light strategy (``tracer.many_lights``): it replaces both the first vertex's light
    sample and the MIS-weighted emission found by its BSDF sample, so nothing is counted twice.

    First-hit AOVs: misses get albedo 1, normal 0, depth MISS_DEPTH, roughness 0; emitters get
    albedo 1 (so that demodulation divides by one there).
    """
    emb = scene.embree()
    lights = scene.lights if lights is None else lights
    n_paths = len(pixels)
    keys = path_keys(seed, pixels, samples)
    jx, jy = uniform2(keys, 0)
    o_rows, d_rows = camera.rays((pixels % width) + jx, (pixels // width) + jy, width, height)
    o, d = np.ascontiguousarray(o_rows.T), np.ascontiguousarray(d_rows.T)
    slot = np.arange(n_paths)  # path index of each live ray
    beta = np.ones((3, n_paths), np.float32)
    prev_pdf = np.zeros(n_paths, np.float32)
    direct = np.zeros((3, n_paths), np.float32)
    indirect = np.zeros((3, n_paths), np.float32)
    albedo = np.ones((3, n_paths), np.float32)
    normal = np.zeros((3, n_paths), np.float32)
    depth = np.full((1, n_paths), MISS_DEPTH, np.float32)
    rough = np.zeros((1, n_paths), np.float32)
    embree_s = 0.0

    tmax = None  # per-ray max distance: -1 marks paths that ended at the last vertex
    b = 0
    while True:
        t0 = time.perf_counter()
        hit = emb.run(o_rows, d_rows, dists=tmax, output=1)
        embree_s += time.perf_counter() - t0
        prim, t = hit["primID"], hit["tfar"]
        tri = np.maximum(prim, 0)  # misses (-1) read triangle 0's rows, which are masked out
        g = scene.table.take(tri, axis=1)  # (9, n)
        n = g[0:3]
        cos_i = -dot(d, n)
        hits = prim >= 0
        front = hits & (cos_i > 0)
        emitted = front & (g[8] > 0)
        p = o + np.where(hits, t, np.float32(0)) * d  # misses have t = inf
        sink = direct if b <= 1 else indirect

        if emitted.any():
            e = np.flatnonzero(emitted)
            le = scene.emission.take(prim[e], axis=0).T * beta[:, e]
            if b > 0:  # a BSDF-sampled hit: MIS against the light sampler (ray dirs are unit)
                le *= power_heuristic(prev_pdf[e], light_pdf(lights, prim[e], t[e], cos_i[e]))
            if b == 1 and direct0 is not None:
                le[:] = 0  # the first vertex's direct light is direct0
            _scatter_add(sink, slot[e], le)
        if b == 0:  # first-hit AOVs; here slot is arange(n_paths)
            alb = g[3:6].copy()
            scene.apply_texture(alb, tri, p)
            albedo[:] = np.where(emitted | ~hits, np.float32(1), alb)
            normal[:] = n * hits
            depth[0] = np.where(hits, camera.depth(p), np.float32(MISS_DEPTH))
            rough[0] = g[6] * hits
        if 0 <= max_depth <= b + 1:
            break

        # the one compaction per vertex: misses, back faces (one-sided surfaces end a path,
        # as Mitsuba's diffuse does) and paths ended by the last vertex's roulette leave
        k = np.flatnonzero(front)
        if len(k) == 0:
            break
        tri, slot, keys = tri.take(k), slot.take(k), keys.take(k)
        p, g, d, beta = p.take(k, axis=1), g.take(k, axis=1), d.take(k, axis=1), beta.take(k, axis=1)
        n, alb, alpha, glossy = g[0:3], g[3:6], g[6], g[7] > 0
        scene.apply_texture(alb, tri, p)
        wi = -d
        origin = p + EPS * n

        # next-event estimation, MIS-weighted against BSDF sampling
        u1, u2 = uniform2(keys, 1 + 3 * b)
        u_sel, u_rr = uniform2(keys, 3 + 3 * b)
        ls = sample_light(lights, p, u_sel, u1, u2)
        value, pdf_b = eval_bsdf(wi, ls.wi, n, alb, alpha, glossy)
        w = power_heuristic(ls.pdf, pdf_b) / np.where(ls.pdf > 0, ls.pdf, np.float32(np.inf))
        contrib = beta * value * ls.radiance * w
        needed = contrib.max(axis=0) > 0
        if b == 0 and direct0 is not None:
            needed[:] = False
            _scatter_add(direct, slot, direct0.take(slot, axis=0).T)
        t0 = time.perf_counter()
        occluded = emb.run(_rows(origin), _rows(ls.point - origin), query="OCCLUDED",
                           dists=np.where(needed, _SHADOW_T, _SKIP))
        embree_s += time.perf_counter() - t0
        seen = np.flatnonzero(needed & (occluded < 0))
        _scatter_add(direct if b == 0 else indirect, slot[seen], contrib.take(seen, axis=1))

        # BSDF sampling for the next vertex, then Russian roulette (Mitsuba's rule)
        v1, v2 = uniform2(keys, 2 + 3 * b)
        wo, weight, prev_pdf = sample_bsdf(wi, n, alb, alpha, glossy, v1, v2)
        beta *= weight
        bmax = beta.max(axis=0)
        alive = bmax > 0
        if b >= rr_depth:
            q = np.minimum(bmax, np.float32(0.95))
            alive &= u_rr < q
            beta /= np.where(alive, q, np.float32(1))
        o, d = origin, wo
        o_rows, d_rows = _rows(o), _rows(d)
        tmax = np.where(alive, np.float32(np.inf), _SKIP)
        b += 1
    return PathBatch(direct, indirect, albedo, normal, depth, rough, embree_s)
