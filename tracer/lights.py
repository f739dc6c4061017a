"""Area lights: the emissive triangles of a scene, and the one place where lights are sampled.

``sample_light`` is the light-sampling strategy of the integrator (today: pick an emitter with
probability proportional to its power, then a uniform point on it); a new strategy (many-light
sampling, ReSTIR) goes in here behind the same signature, and ``light_pdf`` must stay its pdf so
that MIS against BSDF sampling remains correct.

Emitters are sampled as parallelograms where two emissive triangles form one (every
``rectangle`` light of the scenes: half the emitters, and no square root), else as triangles.
A point on either is a + s1 e1 + s2 e2 with (s1, s2) uniform in the unit square; a triangle
folds the half s1 + s2 > 1 back onto itself, which keeps the density uniform (Pharr et al., PBR
4th ed., sec. A.5.5 gives the equivalent square-root map). A point is uniform on its emitter
either way, so the area pdf on each of its triangles is pmf / (emitter area).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .light_select import alias_table, luminance
from .sampling import dot

_TINY = np.float32(1e-12)


class Lights(NamedTuple):
    """Emissive triangles and the emitters made of them.

    Per emissive triangle (L of them): tri (L,) scene triangle index; a, b, c, normal,
    radiance (L, 3). Per emitter (E <= L, a parallelogram or a triangle): rows (E, 16) float32
    a, e1, e2, normal, radiance, pmf / area (and transposed, ``columns`` (16, E)); fold (E,)
    bool, True for a triangle; owner (L,) the emitter of each emissive triangle; pmf (E,)
    selection probability, drawn in O(1) by the alias table prob, alias (E,). pdf_area: (T,)
    for every scene triangle, pmf / area of its emitter (0 for non-emitters), the area pdf of a
    light sample landing on that triangle. planes (E, 12) float32: per emitter its normal, a
    and the dual vectors f1, f2 of its edges (f1.e1 = 1, f1.e2 = 0, f2.e1 = 0, f2.e2 = 1), and
    first (E,) the scene triangle of its first half, for ``hit_emitters`` (made once here,
    since it runs on every batch)."""

    tri: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    normal: np.ndarray
    radiance: np.ndarray
    rows: np.ndarray
    fold: np.ndarray
    owner: np.ndarray
    pmf: np.ndarray
    prob: np.ndarray
    alias: np.ndarray
    pdf_area: np.ndarray
    columns: np.ndarray  # (16, E): rows transposed, for per-sample gathers
    planes: np.ndarray = None
    first: np.ndarray = None


def _emitters(tris: np.ndarray, emission: np.ndarray) -> tuple[list, np.ndarray]:
    """Group emissive triangles (L, 3, 3) into emitters: ([(a, e1, e2, fold)], owner (L,)).

    Triangles i, i+1 form the parallelogram (a, b, c, a + c - b) when the second is (a, c, d)
    with d = a + c - b and both emit the same radiance (``scene.rectangle``'s two halves)."""
    out, owner, i = [], np.zeros(len(tris), np.int64), 0
    while i < len(tris):
        a, b, c = tris[i]
        if (i + 1 < len(tris) and np.allclose(tris[i + 1], [a, c, a + c - b], atol=1e-9)
                and np.array_equal(emission[i], emission[i + 1])):
            out.append((a, b - a, a + c - b - a, False))
            owner[i:i + 2] = len(out) - 1
            i += 2
        else:
            out.append((a, b - a, c - a, True))
            owner[i] = len(out) - 1
            i += 1
    return out, owner


def build_lights(tris: np.ndarray, normals: np.ndarray, area: np.ndarray,
                 emission: np.ndarray) -> Lights:
    """Lights from scene triangles (T, 3, 3), unit normals (T, 3), areas (T,), emission (T, 3);
    selection proportional to power (area times luminance)."""
    idx = np.nonzero(emission.max(axis=1) > 0)[0]
    if idx.size == 0:
        raise ValueError("scene has no emissive triangle")
    emitters, owner = _emitters(tris[idx], emission[idx])
    first = np.array([np.flatnonzero(owner == k)[0] for k in range(len(emitters))])
    a, e1, e2 = (np.array([em[j] for em in emitters]) for j in range(3))
    fold = np.array([em[3] for em in emitters])
    em_area = np.linalg.norm(np.cross(e1, e2), axis=1) * np.where(fold, 0.5, 1.0)
    radiance = emission[idx][first]
    rows = np.concatenate([a, e1, e2, normals[idx][first], radiance, np.zeros((len(a), 1))],
                          axis=1)
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
    t = tris[idx]
    nrm = normals[idx][first]
    f1, f2 = np.cross(e2, nrm), np.cross(nrm, e1)  # the dual basis of (e1, e2) in the plane
    f1 /= np.einsum("ij,ij->i", e1, f1)[:, None]
    f2 /= np.einsum("ij,ij->i", e2, f2)[:, None]
    lights = Lights(idx.astype(np.int32), f32(t[:, 0]), f32(t[:, 1]), f32(t[:, 2]),
                    f32(normals[idx]), f32(emission[idx]), rows, fold, owner,
                    None, None, None, np.zeros(len(tris), np.float32), None,
                    f32(np.concatenate([nrm, a, f1, f2], axis=1)), idx[first].astype(np.intp))
    return with_selection(lights, em_area * np.maximum(luminance(radiance), 1e-12))


def with_selection(lights: Lights, weight: np.ndarray) -> Lights:
    """``lights`` with emitters selected with probability proportional to ``weight`` (E,)
    (uniform: ones); the alias table, pdf_area and rows change together, so ``light_pdf``
    stays the pdf of ``sample_light``."""
    rows = np.array(lights.rows, np.float64)
    area = np.linalg.norm(np.cross(rows[:, 3:6], rows[:, 6:9]), axis=1) * np.where(lights.fold, 0.5, 1.0)
    pmf = np.asarray(weight, np.float64) / np.sum(weight)
    prob, alias = alias_table(pmf)
    rows[:, 15] = pmf / area
    pdf_area = np.zeros_like(lights.pdf_area)
    pdf_area[lights.tri] = rows[lights.owner, 15]
    return lights._replace(rows=rows.astype(np.float32), pmf=pmf, prob=prob.astype(np.float32),
                           alias=alias.astype(np.intp), pdf_area=pdf_area,
                           columns=np.ascontiguousarray(rows.T, dtype=np.float32))


class LightSample(NamedTuple):
    """point: (3, n) on the light; wi: (3, n) unit direction to it; dist: (n,); radiance:
    (3, n) emitted towards the shading point (0 where it sees the back of the light); pdf: (n,)
    per steradian (finite and positive, also where the radiance is 0)."""

    point: np.ndarray
    wi: np.ndarray
    dist: np.ndarray
    radiance: np.ndarray
    pdf: np.ndarray


def select_light(lights: Lights, u: np.ndarray) -> np.ndarray:
    """Emitter indices (n,) drawn with probability ``lights.pmf`` from uniforms u (n,):
    Walker's alias method (Vose 1991), u * E giving the column (integer part) and the coin
    (fraction). The selection probabilities are exact to 2^-24, the uniforms' resolution, as
    with an inverted cdf."""
    x = u * np.float32(len(lights.prob))
    column = np.floor(x)
    i = np.minimum(column.astype(np.intp), len(lights.prob) - 1)
    other = lights.alias.take(i)
    return other + (i - other) * (x - column < lights.prob.take(i))


def sample_light(lights: Lights, p: np.ndarray, u_sel: np.ndarray, u1: np.ndarray,
                 u2: np.ndarray) -> LightSample:
    """Sample a point on the lights as seen from shading points p (3, n): value and pdf.

    The one light-sampling strategy of the integrator: an emitter by ``select_light`` (u_sel;
    unused, may be None, when there is one emitter), then a uniform point on it from (u1, u2).
    The pdf is converted from area to solid angle, pdf_area * dist^2 / cos(theta_light)
    (Veach 1997, eq. 8.10); the cosine is clamped to 1e-12 where the light faces away.
    """
    if len(lights.prob) == 1:  # one emitter: its row broadcasts, nothing to gather
        g = lights.columns  # (16, 1)
        fold = bool(lights.fold[0])
    else:
        k = select_light(lights, u_sel)
        g = lights.columns.take(k, axis=1, mode="clip")  # (16, n); k is in range: no check
        fold = lights.fold.take(k) if lights.fold.any() else False
    if fold is not False:
        over = (u1 + u2 > 1) & fold  # fold the far half of the square onto the triangle
        u1 = u1 + over * (1 - 2 * u1)
        u2 = u2 + over * (1 - 2 * u2)
    q = g[0:3] + u1 * g[3:6]
    q += u2 * g[6:9]
    d = q - p
    dist2 = dot(d, d)
    inv = 1.0 / np.sqrt(dist2)
    d *= inv
    cos_l = -dot(d, g[9:12])
    radiance = g[12:15] * (cos_l > 0)
    pdf = g[15] * dist2 / np.maximum(cos_l, _TINY)
    return LightSample(q, d, dist2 * inv, radiance, pdf)


def hit_emitters(lights: Lights, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest intersection of rays o + t d (3, n each, d of any length, t > 0) with the
    emitters alone, either side: (tri (n,) intp, t (n,) float32), tri the scene triangle hit
    (for a parallelogram its first triangle: both share normal, radiance and pdf) or -1 with
    t = inf. Ray-plane distance, then the hit's coordinates (s1, s2) in the emitter's edge
    basis from the dual vectors of its edges; inside: both in [0, 1] (and s1 + s2 <= 1 for a
    triangle). One loop iteration per emitter: for scenes with a few of them."""
    n = o.shape[1]
    best_t, best = np.full(n, np.inf, np.float32), np.full(n, -1, np.intp)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, plane in enumerate(lights.planes):
            n32, a32, f1, f2 = plane[0:3], plane[3:6, None], plane[6:9], plane[9:12]
            q = o - a32
            t = np.einsum("i,in->n", n32, q)
            t /= np.einsum("i,in->n", -n32, d)
            q += t * d
            s1, s2 = np.einsum("i,in->n", f1, q), np.einsum("i,in->n", f2, q)
            inside = (t > 0) & (t < best_t) & (s1 >= 0) & (s2 >= 0)
            inside &= (s1 + s2 <= 1) if lights.fold[k] else (s1 <= 1) & (s2 <= 1)
            best_t[inside] = t[inside]
            best[inside] = lights.first[k]
    return best, best_t


def light_pdf(lights: Lights, tri: np.ndarray, dist: np.ndarray, cos_l: np.ndarray) -> np.ndarray:
    """Solid-angle pdf with which ``sample_light`` would have produced a hit on emitter triangle
    ``tri`` (n,) at distance dist (n,) and cosine cos_l (n,) > 0 at the light."""
    return np.take(lights.pdf_area, tri) * dist * dist / np.maximum(cos_l, _TINY)
