"""Area lights: the emissive triangles of a scene, and the one place where lights are sampled.

``sample_light`` is the light-sampling strategy of the integrator (today: pick a triangle with
probability proportional to its power, then a uniform point on it); a new strategy (many-light
sampling, ReSTIR) goes in here behind the same signature, and ``light_pdf`` must stay its pdf so
that MIS against BSDF sampling remains correct.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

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


def build_lights(tris: np.ndarray, normals: np.ndarray, area: np.ndarray,
                 emission: np.ndarray) -> Lights:
    """Lights from scene triangles (T, 3, 3), unit normals (T, 3), areas (T,), emission (T, 3)."""
    idx = np.nonzero(emission.max(axis=1) > 0)[0]
    if idx.size == 0:
        raise ValueError("scene has no emissive triangle")
    lum = emission[idx] @ np.array([0.2126, 0.7152, 0.0722])
    power = area[idx] * np.maximum(lum, 1e-12)
    p = power / power.sum()
    pdf_area = np.zeros(len(tris), np.float32)
    pdf_area[idx] = p / area[idx]
    cdf = np.cumsum(p)
    cdf[-1] = 1.0
    f32 = lambda x: np.ascontiguousarray(x, dtype=np.float32)  # noqa: E731
    return Lights(idx.astype(np.int32), f32(tris[idx, 0]), f32(tris[idx, 1]), f32(tris[idx, 2]),
                  f32(normals[idx]), f32(emission[idx]), cdf, pdf_area)


class LightSample(NamedTuple):
    """point: (n, 3) on the light; wi: (n, 3) unit direction to it; dist: (n,); radiance: (n, 3) emitted
    towards the shading point (0 when it sees the back of the light); pdf: (n,) per steradian."""

    point: np.ndarray
    wi: np.ndarray
    dist: np.ndarray
    radiance: np.ndarray
    pdf: np.ndarray


def sample_light(lights: Lights, p: np.ndarray, u_sel: np.ndarray, u1: np.ndarray,
                 u2: np.ndarray) -> LightSample:
    """Sample a point on the lights as seen from shading points p (n, 3): value and pdf.

    pdf is converted from area to solid angle: pdf_area * dist^2 / cos(theta_light)
    (Veach 1997, eq. 8.10). Points on the back of a one-sided light get radiance 0, pdf 0.
    """
    k = np.minimum(np.searchsorted(lights.cdf, u_sel, side="right"), len(lights.cdf) - 1)
    q = uniform_triangle(lights.a[k], lights.b[k], lights.c[k], u1, u2)
    d = q - p
    dist2 = dot(d, d)
    dist = np.sqrt(dist2)
    wi = d / np.maximum(dist, 1e-30)[:, None]
    cos_l = -dot(wi, lights.normal[k])
    front = cos_l > 0
    pdf = np.where(front, lights.pdf_area[lights.tri[k]] * dist2 / np.where(front, cos_l, 1.0), 0.0)
    radiance = np.where(front[:, None], lights.radiance[k], 0.0)
    return LightSample(q.astype(np.float32), wi.astype(np.float32), dist.astype(np.float32),
                       radiance.astype(np.float32), pdf.astype(np.float32))


def light_pdf(lights: Lights, tri: np.ndarray, dist: np.ndarray, cos_l: np.ndarray) -> np.ndarray:
    """Solid-angle pdf with which ``sample_light`` would have produced a hit on emitter triangle
    ``tri`` (n,) at distance dist (n,) and cosine cos_l (n,) > 0 at the light."""
    return lights.pdf_area[tri] * dist * dist / np.maximum(cos_l, 1e-12)
