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

Random-number dimensions of path key k: 0 = pixel jitter, then per vertex b:
1 + 3b = light point, 2 + 3b = BSDF direction, 3 + 3b = (light choice, roulette).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .camera import Camera
from .lights import light_pdf, sample_light
from .materials import bsdf_eval, bsdf_sample
from .rng import path_keys, uniform2
from .sampling import dot, power_heuristic
from .scene import Scene

EPS = np.float32(2e-4)     # ray-origin offset along the normal, scene units
MISS_DEPTH = 1.0e4         # depth AOV of camera rays that hit nothing


class PathBatch(NamedTuple):
    """Per-path results of ``trace`` (N paths). direct, indirect: (N, 3) radiance; albedo,
    normal: (N, 3) at the first hit; depth, roughness: (N,); embree_s: seconds inside Embree."""

    direct: np.ndarray
    indirect: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    roughness: np.ndarray
    embree_s: float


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
    o, d = camera.rays((pixels % width) + jx, (pixels // width) + jy, width, height)
    slot = np.arange(n_paths)
    beta = np.ones((n_paths, 3), np.float32)
    prev_pdf = np.zeros(n_paths, np.float32)
    direct = np.zeros((n_paths, 3), np.float32)
    indirect = np.zeros((n_paths, 3), np.float32)
    albedo = np.ones((n_paths, 3), np.float32)
    normal = np.zeros((n_paths, 3), np.float32)
    depth = np.full(n_paths, MISS_DEPTH, np.float32)
    rough = np.zeros(n_paths, np.float32)
    embree_s = 0.0

    b = 0
    while len(slot):
        t0 = time.perf_counter()
        hit = emb.run(o, d, output=1)
        embree_s += time.perf_counter() - t0
        h = np.nonzero(hit["primID"] >= 0)[0]
        tri, t = hit["primID"][h], hit["tfar"][h]
        d, beta, slot, keys, prev_pdf = d[h], beta[h], slot[h], keys[h], prev_pdf[h]
        p = o[h] + t[:, None] * d
        n = scene.normals[tri]
        cos_i = -dot(d, n)
        front = cos_i > 0
        emitted = front & (lights.pdf_area[tri] > 0)
        sink = direct if b <= 1 else indirect

        if emitted.any():
            e = np.nonzero(emitted)[0]
            le = scene.emission[tri[e]] * beta[e]
            if b > 0:  # a BSDF-sampled hit: MIS against the light sampler (ray dirs are unit)
                le *= power_heuristic(prev_pdf[e], light_pdf(lights, tri[e], t[e], cos_i[e]))[:, None]
            if b == 1 and direct0 is not None:
                le[:] = 0  # the first vertex's direct light is direct0
            sink[slot[e]] += le
        if b == 0:
            albedo[slot] = np.where(emitted[:, None], 1.0, scene.albedo_at(tri, p))
            normal[slot] = n
            depth[slot] = camera.depth(p)
            rough[slot] = scene.alpha[tri]
        if 0 <= max_depth <= b + 1:
            break

        # one-sided surfaces: a path that meets a back face ends (Mitsuba's diffuse does too)
        f = np.nonzero(front)[0]
        tri, p, n, d, beta, slot, keys = tri[f], p[f], n[f], d[f], beta[f], slot[f], keys[f]
        wi = -d
        alb, alpha, glossy = scene.albedo_at(tri, p), scene.alpha[tri], scene.glossy[tri]
        origin = p + EPS * n

        # next-event estimation, MIS-weighted against BSDF sampling
        u1, u2 = uniform2(keys, 1 + 3 * b)
        u_sel, u_rr = uniform2(keys, 3 + 3 * b)
        ls = sample_light(lights, p, u_sel, u1, u2)
        value, pdf_b = bsdf_eval(wi, ls.wi, n, alb, alpha, glossy)
        w = np.where(ls.pdf > 0, power_heuristic(ls.pdf, pdf_b) / np.where(ls.pdf > 0, ls.pdf, 1), 0)
        contrib = beta * value * ls.radiance * w[:, None]
        needed = contrib.max(axis=1) > 0
        if b == 0 and direct0 is not None:
            needed[:] = False
            direct[slot] += direct0[slot]
        # unneeded shadow rays get a negative length: Embree skips them
        t0 = time.perf_counter()
        occluded = emb.run(origin, ls.point - origin, query="OCCLUDED",
                           dists=np.where(needed, np.float32(1 - 1e-3), np.float32(-1)))
        embree_s += time.perf_counter() - t0
        seen = np.nonzero(needed & (occluded < 0))[0]
        (direct if b == 0 else indirect)[slot[seen]] += contrib[seen]

        # BSDF sampling for the next vertex, then Russian roulette (Mitsuba's rule)
        v1, v2 = uniform2(keys, 2 + 3 * b)
        wo, weight, pdf = bsdf_sample(wi, n, alb, alpha, glossy, v1, v2)
        beta = beta * weight
        bmax = beta.max(axis=1)
        alive = bmax > 0
        if b >= rr_depth:
            q = np.minimum(bmax, 0.95)
            alive &= u_rr < q
            beta /= np.where(alive, q, 1)[:, None]
        a = np.nonzero(alive)[0]
        o, d, beta, slot, keys, prev_pdf = origin[a], wo[a], beta[a], slot[a], keys[a], pdf[a]
        b += 1
    return PathBatch(direct, indirect, albedo, normal, depth, rough, embree_s)
