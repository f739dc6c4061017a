"""Area lights: the emissive triangles of a scene, and the one place where lights are sampled.

``sample_light`` is the light-sampling strategy of the integrator (today: pick a triangle with
probability proportional to its power, then a uniform point on it); a new strategy (many-light
sampling, ReSTIR) goes in here behind the same signature, and ``light_pdf`` must stay its pdf so
that MIS against BSDF sampling remains correct.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .light_select import luminance
from .sampling import dot, uniform_triangle


class Lights(NamedTuple):
    """Emissive triangles. tri: (L,) scene triangle index; a, b, c, normal, radiance: (L, 3);
    cdf: (L,) of the selection probability; pdf_area: (T,) selection pdf / area for every scene
    triangle (0 for non-emitters), the area pdf of a light sample landing on that triangle."""

    tri: np.ndarray
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    normal: np.ndarray
    radiance: np.ndarray
    cdf: np.ndarray
    pdf_area: np.ndarray
    geometry: np.ndarray  # (15, L): a, b - a, c - a, normal, radiance; gathered at once


def build_lights(tris: np.ndarray, normals: np.ndarray, area: np.ndarray,
                 emission: np.ndarray) -> Lights:
    """Lights from scene triangles (T, 3, 3), unit normals (T, 3), areas (T,), emission (T, 3)."""
    idx = np.nonzero(emission.max(axis=1) > 0)[0]
    if idx.size == 0:
        raise ValueError("scene has no emissive triangle")
    lum = luminance(emission[idx])
    power = area[idx] * np.maximum(lum, 1e-12)
    p = power / power.sum()
    pdf_area = np.zeros(len(tris), np.float32)
    pdf_area[idx] = p / area[idx]
    cdf = np.cumsum(p)
    cdf[-1] = 1.0
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
    a, b, c = tris[idx, 0], tris[idx, 1], tris[idx, 2]
    geometry = np.concatenate([a, b - a, c - a, normals[idx], emission[idx]], axis=1).T
    return Lights(idx.astype(np.int32), f32(a), f32(b), f32(c), f32(normals[idx]),
                  f32(emission[idx]), cdf, pdf_area, f32(geometry))


class LightSample(NamedTuple):
    """point: (3, n) on the light; wi: (3, n) unit direction to it; dist: (n,); radiance:
    (3, n) emitted towards the shading point (0 where it sees the back of the light); pdf: (n,)
    per steradian (0 likewise)."""

    point: np.ndarray
    wi: np.ndarray
    dist: np.ndarray
    radiance: np.ndarray
    pdf: np.ndarray


def sample_light(lights: Lights, p: np.ndarray, u_sel: np.ndarray, u1: np.ndarray,
                 u2: np.ndarray) -> LightSample:
    """Sample a point on the lights as seen from shading points p (3, n): value and pdf.

    The one light-sampling strategy of the integrator: a triangle by ``lights.cdf``, then a
    uniform point on it. The pdf is converted from area to solid angle,
    pdf_area * dist^2 / cos(theta_light) (Veach 1997, eq. 8.10).
    """
    k = np.minimum(np.searchsorted(lights.cdf, u_sel, side="right"), len(lights.cdf) - 1)
    g = np.take(lights.geometry, k, axis=1)  # (15, n)
    q = uniform_triangle(g[0:3], g[3:6], g[6:9], u1, u2)
    d = q - p
    dist2 = dot(d, d)
    dist = np.sqrt(dist2)
    wi = d * (1.0 / np.maximum(dist, np.float32(1e-30)))
    cos_l = -dot(wi, g[9:12])
    front = cos_l > 0
    pdf = np.take(lights.pdf_area, np.take(lights.tri, k)) * dist2 / np.where(front, cos_l, np.float32(np.inf))
    return LightSample(q, wi, dist, g[12:15] * front, pdf)



def light_pdf(lights: Lights, tri: np.ndarray, dist: np.ndarray, cos_l: np.ndarray) -> np.ndarray:
    """Solid-angle pdf with which ``sample_light`` would have produced a hit on emitter triangle
    ``tri`` (n,) at distance dist (n,) and cosine cos_l (n,) > 0 at the light."""
    return np.take(lights.pdf_area, tri) * dist * dist / np.maximum(cos_l, np.float32(1e-12))
