"""The two reflection models the scenes need: Lambertian diffuse and GGX glossy reflection.

Both are one-sided, like Mitsuba 3's: light and viewer must be on the side the normal points
to, otherwise the value is zero. Conventions: ``wi`` points to the viewer, ``wo`` to the light
(or the next vertex); ``n`` is the unit shading normal; all (n, 3) float32. "value" is
f(wi, wo) * cos(theta_o); "weight" is value / pdf, the factor a sampled path's throughput gets.

Per-hit parameters: ``albedo`` (n, 3) (diffuse reflectance, or the Fresnel reflectance at normal
incidence F0 of the glossy model), ``alpha`` (n,) the GGX roughness, ``glossy`` (n,) bool.
"""

from __future__ import annotations

import numpy as np

from .sampling import INV_PI, cosine_hemisphere, dot, ggx_d, ggx_g1, ggx_half_vector, normalize


def _schlick(f0: np.ndarray, cos_d: np.ndarray) -> np.ndarray:
    """Schlick's Fresnel approximation (Schlick 1994, eq. 15), (n, 3)."""
    m = np.clip(1.0 - cos_d, 0.0, 1.0)
    return f0 + (1.0 - f0) * (m ** 5)[:, None]


def _ggx_eval(wi, wo, n, f0, alpha):
    """GGX value (f cos_o, (n, 3)) and pdf (n,) of sampling wo by D(h) cos(theta_h)."""
    cos_i, cos_o = dot(wi, n), dot(wo, n)
    h = normalize(wi + wo)
    cos_h, cos_d = dot(h, n), dot(wo, h)
    d = ggx_d(cos_h, alpha)
    g = ggx_g1(cos_i, alpha) * ggx_g1(cos_o, alpha)
    ok = (cos_i > 0) & (cos_o > 0) & (cos_d > 0)
    value = _schlick(f0, cos_d) * (d * g / (4.0 * np.maximum(cos_i, 1e-7)))[:, None]
    pdf = d * cos_h / (4.0 * np.maximum(cos_d, 1e-7))
    return np.where(ok[:, None], value, 0.0), np.where(ok, pdf, 0.0)


def bsdf_eval(wi, wo, n, albedo, alpha, glossy):
    """(value (n, 3), pdf (n,)) of reflecting light from wo towards wi."""
    cos_o = dot(wo, n)
    ok = (cos_o > 0) & (dot(wi, n) > 0)
    value = np.where(ok[:, None], albedo * (cos_o * INV_PI)[:, None], 0.0)
    pdf = np.where(ok, cos_o * INV_PI, 0.0)
    if glossy.any():
        g = np.nonzero(glossy)[0]
        value[g], pdf[g] = _ggx_eval(wi[g], wo[g], n[g], albedo[g], alpha[g])
    return value.astype(np.float32), pdf.astype(np.float32)


def bsdf_sample(wi, n, albedo, alpha, glossy, u1, u2):
    """Sample wo: (wo (n, 3), weight (n, 3), pdf (n,)); weight is 0 where the sample fails."""
    wo, pdf = cosine_hemisphere(n, u1, u2)
    weight = np.where((pdf > 0)[:, None], albedo, 0.0)
    if glossy.any():
        g = np.nonzero(glossy)[0]
        wig, ng, a = wi[g], n[g], alpha[g]
        h, _ = ggx_half_vector(ng, a, u1[g], u2[g])
        cos_d = dot(wig, h)
        wog = 2.0 * cos_d[:, None] * h - wig
        cos_i, cos_o, cos_h = dot(wig, ng), dot(wog, ng), dot(h, ng)
        ok = (cos_i > 0) & (cos_o > 0) & (cos_d > 0)
        # value / pdf of the D(h) cos(theta_h) strategy: F G (wi.h) / (cos_i cos_h)
        wg = _schlick(albedo[g], cos_d) * (ggx_g1(cos_i, a) * ggx_g1(cos_o, a) * cos_d
                                          / np.maximum(cos_i * cos_h, 1e-7))[:, None]
        pg = ggx_d(cos_h, a) * cos_h / (4.0 * np.maximum(cos_d, 1e-7))
        wo[g] = wog
        weight[g] = np.where(ok[:, None], wg, 0.0)
        pdf[g] = np.where(ok, pg, 0.0)
    return wo, weight.astype(np.float32), pdf.astype(np.float32)
