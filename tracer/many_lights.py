"""The ``--lights`` strategies on the tracer's scenes: direct light at the first hit.

Glue between the tracer (scene, camera, materials, Embree, counter-based RNG) and the
estimators of ``restir``: it builds the first-hit G-buffer of every (pixel, sample) path with
the integrator's own pixel jitter (dimension 0 of the path key), so that a path's first vertex
here is the integrator's first vertex, and it estimates the direct light there with

- ``uniform`` / ``power``: one light sample, light selection uniform or by power (NEE);
- ``ris``: RIS with ``ris_m`` candidates from power selection and one shadow ray;
- ``restir``: ReSTIR DI over the whole image (a ``restir.ReSTIR`` carries its reservoirs from
  frame to frame); the samples of a pixel are its independent reservoir chains.

All are pure light-sampling estimators (no MIS against BSDF sampling at this vertex).
Random numbers: ``tracer.rng`` keys of (seed, pixel, sample + frame * 2^32), counters from
2^20 on, disjoint from the integrator's per-vertex dimensions.
"""

from __future__ import annotations

import functools
import math
from typing import Optional

import numpy as np

from . import restir as rs
from .camera import Camera
from .integrator import EPS, MISS_DEPTH, primary_directions
from .light_select import LightSet
from .lights import with_selection
from .materials import bsdf_eval
from .rng import mix64, path_keys
from .scene import Scene

STRATEGIES = ("uniform", "power", "ris", "restir")
_DIM0 = 1 << 20
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # splitmix64's increment (as in rng)


class KeyedRNG:
    """``random(shape)`` like numpy's Generator, drawn from counter-based keys (one per row).

    Each call consumes fresh counters of the row keys, so a result depends only on
    (key, call order), never on batching.
    """

    def __init__(self, keys: np.ndarray, dim: int = _DIM0):
        self.keys, self.dim = keys, dim

    def random(self, shape) -> np.ndarray:
        """float32 uniforms of ``shape`` (N, ...): the values ``rng.uniform2`` gives for the
        next counters of each key, all counters hashed in one vectorised pass."""
        shape = (shape,) if np.isscalar(shape) else tuple(shape)
        if shape[0] != len(self.keys):
            raise ValueError(f"KeyedRNG has {len(self.keys)} keys, asked for shape {shape}")
        k = math.prod(shape[1:])
        h = (k + 1) // 2
        dims = np.arange(self.dim + 1, self.dim + 1 + h, dtype=np.uint64)
        self.dim += h
        z = mix64(self.keys[None, :] + (dims * _GOLDEN)[:, None])  # (h, N), as uniform2
        bits = np.stack([(z >> np.uint64(32)).astype(np.uint32), z.astype(np.uint32)], axis=1)
        bits = bits.reshape(2 * h, -1)[:k]
        bits >>= np.uint32(9)  # 23 bits of mantissa of a float in [1, 2), minus one
        bits |= np.uint32(0x3F800000)
        u = bits.view(np.float32)
        u -= np.float32(1)
        return u.T.reshape(shape)


@functools.lru_cache(maxsize=16)
def light_set(scene: Scene) -> LightSet:
    """The scene's emissive triangles as a LightSet (one per scene object)."""
    lt = scene.lights
    return LightSet(np.stack([lt.a, lt.b, lt.c], axis=1), lt.radiance)


def visibility(scene: Scene):
    """Shadow-ray query visible(p, n, x, nx) -> (N,) bool, with the integrator's offsets."""
    emb = scene.occluders()

    def visible(p, n, x, nx):
        o = (p + EPS * n).astype(np.float32)
        d = (x - o).astype(np.float32)  # unnormalised: tfar 1 - 1e-3 stops just short of x
        occ = emb.run(o, d, query="OCCLUDED", dists=np.full(len(o), 1 - 1e-3, np.float32))
        return occ < 0

    return visible


def _tracer_bsdf(pts: rs.ShadingPoints, wl: np.ndarray) -> np.ndarray:
    """The tracer's BSDF value f cos towards the light (its ``wi`` is our ``wo``)."""
    return bsdf_eval(pts.wo.astype(np.float32), wl.astype(np.float32), pts.n, pts.albedo,
                     pts.extra["alpha"], pts.extra["glossy"])[0]


def gbuffer(scene: Scene, camera: Camera, pixels: np.ndarray, samples: np.ndarray, *,
            seed: int, width: int, height: int) -> rs.ShadingPoints:
    """First hits of the integrator's camera paths (pixels = y * width + x, samples: (N,)).

    Back faces end a path there (one-sided surfaces, as in the integrator): not valid; misses
    are not valid either (their point is MISS_DEPTH along the ray).
    """
    d = np.ascontiguousarray(primary_directions(camera, path_keys(seed, pixels, samples), pixels,
                                                width, height).T)
    o = np.broadcast_to(np.asarray(camera.origin, np.float32), d.shape)
    prim = scene.embree().run(o, d, output=1)
    ok = prim["primID"] >= 0
    tri = np.maximum(prim["primID"], 0)
    p = o + (ok * prim["tfar"] + ~ok * np.float32(MISS_DEPTH))[:, None] * d
    n = scene.normals[tri] * ok[:, None]
    front = ok & (_rows_dot(d, n) < 0)
    glossy = scene.glossy[tri] & front
    return rs.ShadingPoints(p.astype(np.float64), n, -d, scene.albedo_at(tri, p),
                            camera.depth(p.T), front,
                            {"alpha": scene.alpha[tri], "glossy": glossy}, _tracer_bsdf,
                            specular=glossy)


def _rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of (N, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def direct_light(scene: Scene, pts: rs.ShadingPoints, pixels: np.ndarray,
                 samples: np.ndarray, *, strategy: str, seed: int, frame: int = 0,
                 ris_m: int = 32, restir: Optional[rs.ReSTIR] = None,
                 motion: Optional[np.ndarray] = None, shadows: bool = True) -> np.ndarray:
    """Direct light (N, 3) reflected at the first hits ``pts`` by ``strategy``.

    ``restir`` (required for "restir") holds the ReSTIR state; its points must be the whole
    image for each of its chains (pixels = tile(arange(H*W), S), samples = repeat(arange(S))).
    ``shadows=False`` sets V = 1 (the unshadowed integral, for effective-sample counts).
    """
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown light strategy {strategy!r}; known: {', '.join(STRATEGIES)}")
    keys = path_keys(seed, pixels, samples.astype(np.uint64) + (np.uint64(frame) << np.uint64(32)))
    rng = KeyedRNG(keys)
    lights = light_set(scene)
    vis = visibility(scene) if shadows else None
    if strategy in ("uniform", "power"):
        return rs.nee(pts, lights, strategy, rng, vis)
    if strategy == "ris":
        return rs.shade(pts, rs.ris(pts, lights, ris_m, "power", rng), lights, vis)
    if restir is None:
        raise ValueError("strategy 'restir' needs a restir.ReSTIR state object")
    return restir.frame(pts, lights, rng, vis, motion)


def uniform_lights(lights):
    """The scene's ``Lights`` with uniform instead of power selection of its emitters; the
    selection and ``pdf_area`` change together (``lights.with_selection``), so the
    integrator's ``light_pdf`` (its MIS against BSDF sampling) stays the pdf of
    ``sample_light``."""
    return with_selection(lights, np.ones(len(lights.pmf)))


def first_vertex_direct(scene: Scene, frame: int, *, spp: int, seed: int, width: int,
                        height: int, strategy: str, ris_m: int = 32,
                        restir: Optional[rs.ReSTIR] = None, jitter: bool = False) -> np.ndarray:
    """Direct light reflected at the first vertex of every path of a frame, (spp, H*W, 3).

    Path (pixel, sample) here is the integrator's path (pixel, sample): same key, same jitter,
    same first hit. For "restir" the spp samples of a pixel are its ``spp`` reservoir chains
    and ``restir`` (shape (H, W), ``spp`` chains) carries the reservoirs to the next frame;
    temporal reuse reprojects each path's first hit into the previous frame's camera.
    ``jitter``: the cameras carry their frames' sub-pixel jitter (as ``render(jitter=True)``).
    """
    npix = width * height
    pix = np.tile(np.arange(npix), spp)
    smp = np.repeat(np.arange(spp), npix)
    cam = scene.camera(frame, jitter)
    pts = gbuffer(scene, cam, pix, smp, seed=seed, width=width, height=height)
    motion = None
    if strategy == "restir" and frame > 0:
        prev = scene.camera(frame - 1, jitter).project(pts.p, width, height)
        centre = np.stack([pix % width + 0.5, pix // width + 0.5], axis=1)
        motion = prev - centre
    out = direct_light(scene, pts, pix, smp, strategy=strategy, seed=seed, frame=frame,
                       ris_m=ris_m, restir=restir, motion=motion)
    return out.reshape(spp, npix, 3)


# The ReSTIR DI configuration of ``--lights restir``: the unbiased one that did best at
# equal time on both the still and the moving camera in ``python -m studies.many_lights
# --scan`` (few candidates, temporal reuse, one spatial neighbour within 10 px; the scan is
# in studies/results/many_lights_equal_time.md). Fields not named keep ReSTIRConfig's.
EQUAL_TIME = {"M": 4, "k": 1, "iterations": 1, "radius": 10.0, "unbiased": True}


def new_restir(width: int, height: int, spp: int, **config) -> rs.ReSTIR:
    """A fresh ReSTIR state for (height, width) images with ``spp`` chains; ``config``:
    fields of ``restir.ReSTIRConfig`` (M, k, radius, iterations, unbiased, ...) over the
    defaults ``EQUAL_TIME``."""
    return rs.ReSTIR(rs.ReSTIRConfig(**{**EQUAL_TIME, **config}), (height, width), spp)


def emitter_free_mask(scene: Scene, frame: int, width: int, height: int,
                      grid: int = 16) -> np.ndarray:
    """(H, W) bool: True where none of a grid x grid stratified set of camera rays through
    the pixel sees the front of an emitter.

    Errors of light sampling are measured there: a lamp seen directly is the same in every
    strategy, and its anti-aliasing noise (pixel jitter over its edge) is no light sampling.
    The grid (not random jitter) also catches lamps covering a few percent of a pixel.
    """
    n = width * height
    off = (np.arange(grid) + 0.5) / grid
    gx, gy = np.meshgrid(off, off)
    pix = np.repeat(np.arange(n), grid * grid)
    x = pix % width + np.tile(gx.ravel(), n)
    y = pix // width + np.tile(gy.ravel(), n)
    o, d = scene.camera(frame).rays(x, y, width, height)
    tri = scene.embree().run(o, d)  # primID, -1 for misses
    ok = tri >= 0
    t = np.maximum(tri, 0)
    lit = ok & (scene.lights.pdf_area[t] > 0) & (np.einsum("ij,ij->i", d, scene.normals[t]) < 0)
    return ~lit.reshape(n, grid * grid).any(axis=1).reshape(height, width)
