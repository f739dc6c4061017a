"""Wavefront unidirectional path tracing with next-event estimation and MIS.

One call traces a batch of camera paths, bounce by bounce: all live rays of a bounce go to
Embree in one ``run`` call, all shadow rays in one occlusion query, and terminated paths are
compacted away (once a tenth of the rays or more have ended; until then they ride along with
zero throughput and skipped rays). At the last vertex of a fixed max depth only emission
counts, so in scenes with few emitters the nearest emitter along each ray is found in numpy
and one occlusion query replaces the closest-hit query. Closest hits ask Embree for the
triangle only (its full output costs more per ray); the distance to it is that to its
plane, from the normal already gathered. In a room (``Scene.walls``) the walls are intersected
in numpy and Embree gets only what stands inside (``box_walls``). Shadow rays go to
``scene.occluders()``, the scene without its enclosing walls, which no shadow ray can cross
(fewer, smaller triangles for Embree's occlusion queries). The estimator is
Mitsuba 3's ``path`` integrator (and
pbrt-v4's ``PathIntegrator``): at every vertex, emission weighted by the power heuristic
against the light-sampling pdf, one light sample weighted against the BSDF pdf, one BSDF sample
to continue, Russian roulette from vertex ``rr_depth`` on (Veach 1997, ch. 9; Pharr, Jakob and
Humphreys, PBR 4th ed., sec. 13.4).

Depth convention (Mitsuba's): vertex b = 0 is the camera ray's hit; ``max_depth`` counts
vertices, so 1 = emitters seen directly, 2 = direct light only, -1 = unbounded.

Random-number dimensions of path key k (``uniform2``, two numbers each): 0 = pixel jitter,
then per vertex b: 1 + 3b = light point, 2 + 3b = BSDF direction, 3 + 3b = (light choice,
roulette), drawn only where one of them is used (several emitters, or b >= rr_depth).

Path state is component-first (3, n) float32 (see ``sampling``); Embree reads it through
transposed (n, 3) views (embreex takes strided arrays, as fast as contiguous rows, and the
copies would cost a share of the render).
Compaction uses ``np.take``, much faster than fancy indexing for these arrays.
Diffuse sample directions stay unnormalised (``sampling.cosine_hemisphere``): Embree needs
only a direction, and the few quantities that need the unit vector (MIS at an emitter hit,
glossy lobes) normalise their own subset.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .box_walls import closest_hits
from .camera import Camera
from .lights import hit_emitters, light_pdf, sample_light
from .materials import eval_bsdf, sample_bsdf
from .rng import path_keys, uniform2
from .sampling import dot, power_heuristic
from .scene import Scene

EPS = np.float32(2e-4)     # ray-origin offset along the normal, scene units
MISS_DEPTH = 1.0e4         # depth AOV of camera rays that hit nothing (and of hits beyond it)
_SHADOW_T = np.float32(1 - 1e-3)  # shadow rays stop just short of the light point
_BIG = np.float32(1e30)           # the length of an unbounded ray (finite: it is a product)
_TINY = np.float32(1e-30)
FEW_EMITTERS = 4  # up to this many, the last vertex tests the emitters in numpy (see trace)
COMPACT_BELOW = 0.9  # compact the live rays once this share or fewer of them go on


# the per-path outputs of ``trace``: name, rows; stacked in this order in PathBatch.channels
PATH_CHANNELS = (("direct", 3), ("indirect", 3), ("albedo", 3), ("normal", 3), ("depth", 1),
                 ("roughness", 1))


class PathBatch(NamedTuple):
    """Per-path results of ``trace`` (N paths), component-first: direct, indirect: (3, N)
    radiance; albedo, normal: (3, N) at the first hit; depth, roughness: (1, N), all views
    of ``channels`` (14, N) (rows in PATH_CHANNELS order, summed per pixel in one pass);
    embree_s: seconds spent inside Embree."""

    direct: np.ndarray
    indirect: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    roughness: np.ndarray
    embree_s: float
    channels: np.ndarray


def _scatter_add(dst: np.ndarray, idx: np.ndarray, src: np.ndarray) -> None:
    """dst[:, idx] += src, row by row (``ufunc.at`` is faster than fancy ``+=`` here)."""
    for c in range(len(dst)):
        np.add.at(dst[c], idx, src[c])


def _skip_unless(mask: np.ndarray, length: np.float32) -> np.ndarray:
    """Ray lengths (n,) float32: ``length`` where mask, else -1 (Embree skips the ray); a
    product, since ``np.where`` on random masks is much slower than arithmetic."""
    out = mask.astype(np.float32)
    out *= length + np.float32(1)
    out -= np.float32(1)
    return out


def primary_directions(camera: Camera, keys: np.ndarray, pixels: np.ndarray, width: int,
                       height: int) -> np.ndarray:
    """Unit directions (3, N) of the camera rays of path keys ``keys``: each at a uniform
    position in its pixel (dimension 0 of the key), the box pixel filter."""
    jx, jy = uniform2(keys, 0)
    y = pixels // width  # a division by a scalar is faster than divmod
    x = pixels - y * width
    return camera.directions(x.astype(np.float32) + jx, y.astype(np.float32) + jy, width, height)


def with_first_vertex_light(channels: np.ndarray, emit0: np.ndarray, front0: np.ndarray,
                            direct0: np.ndarray, indirect0: np.ndarray,
                            max_depth: int) -> np.ndarray:
    """The outputs ``trace(direct0=..., indirect0=...)`` gives the paths of a traced record,
    without tracing them again: a copy of their ``channels`` (14, N) with the radiance rows
    as that trace sums them (in the same float32 operations, so the same bit for bit): the
    emission seen directly (``emit0``, (3, N)) plus direct0 (N, 3) at the paths with a first
    vertex (``front0``, (N,)), and indirect0 (N, 3) there; none of the two where
    max_depth is 1 (the path ends at its first hit)."""
    out = channels.copy()
    direct, indirect = out[0:3], out[3:6]
    direct[:] = emit0
    indirect[:] = 0
    if not 0 <= max_depth <= 1:
        direct += direct0.T * front0
        indirect += indirect0.T * front0
    return out


def trace(scene: Scene, camera: Camera, pixels: np.ndarray, samples: np.ndarray, *, seed: int,
          width: int, height: int, max_depth: int, rr_depth: int, lights=None,
          direct0=None, keys=None, indirect0=None, record=None) -> PathBatch:
    """Trace one camera path per (pixel, sample) pair; pixels = y * width + x, both (N,) ints.

    ``lights`` replaces the scene's Lights (another selection pmf, e.g. uniform); ``direct0``
    (N, 3), if given, is the direct light reflected at the first vertex estimated by a
    many-light strategy (``tracer.many_lights``): it replaces both the first vertex's light
    sample and the MIS-weighted emission found by its BSDF sample, so nothing is counted twice.

    ``indirect0`` (N, 3), given with ``direct0``, is the indirect light of the first vertex
    estimated elsewhere (ReSTIR GI, ``tracer.restir_gi``): the path then ends at its first
    vertex, whose direct and indirect light are direct0 and indirect0.

    ``record``: a dict to fill with each path's first bounce (for ReSTIR GI's samples):
    ``w1`` (3, N) the throughput after the first vertex (f cos / pdf, with its roulette),
    ``pdf1`` (N,) that BSDF sample's solid-angle pdf, ``xs`` (3, N) the second vertex,
    ``prim1`` (N,) its triangle, ``ok1`` (N,) bool whether there is a second vertex (a front
    hit), ``emit0`` (3, N) the emission seen at the first vertex, ``front0`` (N,) bool whether
    there is a first vertex (a front hit). The indirect output of a
    path is then w1 times the radiance reflected at xs towards the first vertex.

    ``keys``: ``path_keys(seed, pixels, samples)`` if the caller has them (a pixel block's
    keys cost half when the pixel hash is done once per pixel).

    First-hit AOVs: misses get albedo 1, normal 0, depth MISS_DEPTH, roughness 0; emitters get
    albedo 1 (so that demodulation divides by one there).
    """
    emb, occluders, walls = scene.embree(), scene.occluders(), scene.walls()
    lights = scene.lights if lights is None else lights
    surface = scene.table[3:8]  # (5, T): albedo, alpha, glossy
    albedo_rows = surface[0:3]
    emission = np.ascontiguousarray(scene.emission.T)  # (3, T)
    # gathered at every hit in one take (5 rows: one call instead of 3 + 1 + 1): normal, the light
    # pdf_area (> 0: an emitter), the plane offset n . v0
    geometry = scene.table[[0, 1, 2, 8, 9]]
    n_paths = len(pixels)
    keys = path_keys(seed, pixels, samples) if keys is None else keys
    d = primary_directions(camera, keys, pixels, width, height)
    o = np.asarray(camera.origin, np.float32)[:, None]  # (3, 1): every camera ray starts there
    slot = np.arange(n_paths)  # path index of each live ray
    beta = np.ones((3, n_paths), np.float32)
    prev_pdf = None  # solid-angle pdf of the BSDF sample that made each live ray
    out = np.empty((14, n_paths), np.float32)
    out[0:6] = 0  # radiance sums; the AOV rows are written in full at the first hit
    rows = np.cumsum([0] + [c for _, c in PATH_CHANNELS])
    direct, indirect, albedo, normal, depth, rough = (out[a:b] for a, b in zip(rows, rows[1:]))
    embree_s = 0.0

    if record is not None:
        record.update(w1=np.zeros((3, n_paths), np.float32), pdf1=np.zeros(n_paths, np.float32),
                      xs=np.zeros((3, n_paths), np.float32), prim1=np.full(n_paths, -1, np.int64),
                      ok1=np.zeros(n_paths, bool))
    tmax = None  # per-ray max distance: -1 marks paths that ended at the last vertex
    compacted = False  # until the first compaction, slot is arange(n_paths)
    outside = False  # whether a path may be outside the walls (camera rays left the room)
    b = 0
    while True:
        if b > 0 and b + 1 == max_depth and len(lights.rows) <= FEW_EMITTERS:
            # the last vertex counts only emission: the nearest emitter along each ray and one
            # occlusion query up to it (as for shadow rays) replace the closest-hit query
            prim, t = hit_emitters(lights, o, d)
            prim[tmax < 0] = -1  # paths ended by the last vertex's roulette
            c = np.flatnonzero(prim >= 0)  # the few rays towards an emitter (skipped rays
            t0 = time.perf_counter()       # would cost Embree 6 ns each)
            blocked = occluders.run(o.take(c, axis=1).T, d.take(c, axis=1).T,
                                    query="OCCLUDED", dists=t.take(c) * _SHADOW_T)
            embree_s += time.perf_counter() - t0
            prim[c.compress(blocked >= 0)] = -1
        elif walls is not None:  # a room: its walls in numpy, the rest in Embree
            prim, seconds, left = closest_hits(walls[0], walls[1], emb, o, d, tmax, outside)
            embree_s += seconds
            outside |= left  # a path may have left the room: its origins are checked
            t = None
        else:
            t0 = time.perf_counter()
            prim = emb.run(np.broadcast_to(o, (3, len(slot))).T, d.T, dists=tmax)
            embree_s += time.perf_counter() - t0
            t = None  # from the plane, below
        tri = np.maximum(prim, 0)  # misses (-1) read triangle 0's rows, which are masked out
        geo = geometry.take(tri, axis=1, mode="clip")  # tri is in range: skip the check
        n = geo[0:3]
        cos_i = -dot(d, n)  # for b > 0, d is unnormalised (a diffuse sample): |d| cos_i
        hits = prim >= 0
        front = hits & (cos_i > 0)
        if t is None:  # along d to the hit's plane n.x = c: (n.o - c) / cos_i
            t = dot(n, o) - geo[4]
            t /= cos_i + (cos_i == 0)  # misses' t is masked out later
            np.clip(t, -_BIG, _BIG, out=t)  # finite even at a (denormal) grazing cosine
        emitted = front & (geo[3] > 0)
        sink = direct if b <= 1 else indirect

        if emitted.any():
            e = np.flatnonzero(emitted)
            pe = prim.take(e)
            le = emission.take(pe, axis=1) * beta.take(e, axis=1)
            if b > 0:  # a BSDF-sampled hit: MIS against the light sampler
                de = d.take(e, axis=1)
                length = np.sqrt(dot(de, de))
                pdf_l = light_pdf(lights, pe, t.take(e) * length, cos_i.take(e) / length)
                le *= power_heuristic(prev_pdf.take(e), pdf_l)
            if b == 1 and direct0 is not None:
                le[:] = 0  # the first vertex's direct light is direct0
            _scatter_add(sink, slot.take(e), le)
        if record is not None and b == 0:
            record["emit0"] = direct.copy()  # only the emission seen directly so far
            record["front0"] = front.copy()
        if record is not None and b == 1:
            q = np.flatnonzero(front)
            sq = slot.take(q)
            record["xs"][:, sq] = (o + t * d).take(q, axis=1)
            record["prim1"][sq] = prim.take(q)
            record["ok1"][sq] = True
        if b == 0:  # first-hit AOVs; here slot is arange(n_paths) and d is unit
            p = o + np.minimum(t, np.float32(MISS_DEPTH)) * d  # misses: masked out below
            albedo[:] = surface[0:3].take(tri, axis=1)
            scene.apply_texture(albedo, tri, p)
            plain = emitted | ~hits  # albedo 1 (a product: np.where is slow on random masks)
            albedo -= plain * albedo
            albedo += plain
            np.multiply(n, hits, out=normal)
            depth[0] = camera.depth(p)
            depth[0] *= hits  # misses get MISS_DEPTH: products, no boolean assignment
            depth[0] += ~hits * np.float32(MISS_DEPTH)
            np.multiply(surface[3].take(tri), hits, out=rough[0])
        if 0 <= max_depth <= b + 1:
            break

        # misses, back faces (one-sided surfaces end a path, as Mitsuba's diffuse does) and
        # paths ended by the last vertex's roulette leave: compacted away once they are
        # COMPACT_BELOW of the rays, else kept with zero throughput at their ray's origin
        # (t *= 0: t of a miss is finite), where they add nothing and trace no ray
        live, kept = np.count_nonzero(front), None  # kept: the live mask of uncompacted rays
        if live == 0:
            break
        if live < COMPACT_BELOW * len(front):  # the hit points, not o, t and d, are taken
            k = np.flatnonzero(front)
            p = (o + t * d).take(k, axis=1)
            tri, slot, keys = tri.take(k), slot.take(k), keys.take(k)
            n, beta = n.take(k, axis=1), beta.take(k, axis=1)
            d = d.take(k, axis=1) if scene.has_glossy else None  # only glossy lobes read wi
            compacted = True
        else:
            if live < len(front):
                beta *= front
                t *= front
                kept = front
            p = o + t * d
        if scene.has_glossy:
            g = surface.take(tri, axis=1, mode="clip")
            alb, alpha, glossy = g[0:3], g[3], g[4] > 0
        else:  # all diffuse: no roughness or lobe flag to gather (materials accept None)
            alb, alpha, glossy = albedo_rows.take(tri, axis=1, mode="clip"), None, None
        scene.apply_texture(alb, tri, p)
        wi = -d if scene.has_glossy else None  # towards the viewer, any length
        origin = p + EPS * n

        if b == 0 and direct0 is not None and (max_depth == 2 or indirect0 is not None):
            # the first vertex's light is all given (direct light only, or indirect0 too): the
            # second vertex would count only what direct0 and indirect0 replace, so no ray
            # is traced after this
            for given, sink0 in ((direct0, direct), (indirect0, indirect)):
                if given is None:
                    continue
                first = given.take(slot, axis=0).T
                if kept is not None:
                    first = first * kept
                if compacted:  # slots are distinct: a plain fancy add (ufunc.at is slow)
                    sink0[:, slot] += first
                else:
                    sink0 += first
            break

        # next-event estimation, MIS-weighted against BSDF sampling
        u1, u2 = uniform2(keys, 1 + 3 * b)
        u_sel = u_rr = None  # drawn only where used: several emitters, or roulette
        if len(lights.prob) > 1 or b >= rr_depth:
            u_sel, u_rr = uniform2(keys, 3 + 3 * b)
        ls = sample_light(lights, p, u_sel, u1, u2)
        value, pdf_b = eval_bsdf(wi, ls.wi, n, alb, alpha, glossy, facing=True)  # cos_i > 0
        # the power heuristic over the light pdf in one expression: pdf_l / (pdf_l^2 + pdf_b^2)
        w = ls.pdf / np.maximum(ls.pdf * ls.pdf + pdf_b * pdf_b, _TINY)
        contrib = beta * value
        contrib *= ls.radiance
        contrib *= w
        needed = np.maximum(np.maximum(contrib[0], contrib[1]), contrib[2]) > 0
        if b == 0 and direct0 is not None:
            needed[:] = False
            first = direct0.take(slot, axis=0).T
            _scatter_add(direct, slot, first if kept is None else first * kept)
        shadow = ls.point - origin  # unnormalised: length 1 reaches the light point
        t0 = time.perf_counter()
        occluded = occluders.run(origin.T, shadow.T, query="OCCLUDED",
                                 dists=_skip_unless(needed, _SHADOW_T))
        embree_s += time.perf_counter() - t0
        sink = direct if b == 0 else indirect
        if compacted:
            seen = np.flatnonzero(needed & (occluded < 0))
            _scatter_add(sink, slot.take(seen), contrib.take(seen, axis=1))
        else:  # ray i is still path i: no gather or scatter (contrib is 0 where not needed)
            contrib *= needed & (occluded < 0)  # skipped rays report -1 (direct0: none)
            sink += contrib

        # BSDF sampling for the next vertex, then Russian roulette (Mitsuba's rule)
        v1, v2 = uniform2(keys, 2 + 3 * b)
        wo, weight, prev_pdf = sample_bsdf(wi, n, alb, alpha, glossy, v1, v2)
        beta *= weight
        bmax = np.maximum(np.maximum(beta[0], beta[1]), beta[2])
        alive = bmax > 0
        if b >= rr_depth:
            q = np.minimum(bmax, np.float32(0.95))
            alive &= u_rr < q
            beta *= 1.0 / np.maximum(q, _TINY)  # dead paths' beta is never read again
        if record is not None and b == 0:
            record["w1"][:, slot] = beta * alive
            record["pdf1"][slot] = prev_pdf
        o, d = origin, wo
        tmax = _skip_unless(alive, _BIG)
        b += 1
    return PathBatch(direct, indirect, albedo, normal, depth, rough, embree_s, out)
