"""The two reflection models the scenes need: Lambertian diffuse and GGX glossy reflection.

Both are one-sided, like Mitsuba 3's: light and viewer must be on the side the normal points
to, otherwise the value is zero. Conventions: ``wi`` points to the viewer, ``wo`` to the light
(or the next vertex); ``n`` is the unit shading normal; vectors are (3, n) float32 (see
``sampling``). "value" is f(wi, wo) cos(theta_o); "weight" is value / pdf, the factor a
sampled path's throughput gets.

Per-hit parameters: ``albedo`` (3, n) (diffuse reflectance, or the Fresnel reflectance at
normal incidence F0 of the glossy model), ``alpha`` (n,) the GGX roughness, ``glossy`` (n,) bool
(``alpha`` and ``glossy`` may be None where no hit is glossy: a scene without a glossy material
then skips gathering and testing them; ``wi`` may then be None too, where ``eval_bsdf`` is told
``facing``, since the diffuse lobe needs only the normal).
"""

from __future__ import annotations

import numpy as np

from .sampling import INV_PI, cosine_hemisphere, dot, ggx_d, ggx_g1, ggx_half_vector, normalize

_TINY = np.float32(1e-7)


def _schlick(f0: np.ndarray, cos_d: np.ndarray) -> np.ndarray:
    """Schlick's Fresnel approximation (Schlick 1994, eq. 15), (3, n)."""
    m = np.clip(1.0 - cos_d, 0.0, 1.0)
    return f0 + (1.0 - f0) * (m * m * m * m * m)


def _ggx(wi, wo, n, f0, alpha):
    """GGX (value (3, n), pdf (n,)) when wo is sampled by D(h) cos(theta_h) and reflected."""
    cos_i, cos_o = dot(wi, n), dot(wo, n)
    h = normalize(wi + wo)
    cos_h, cos_d = dot(h, n), dot(wo, h)
    ok = (cos_i > 0) & (cos_o > 0) & (cos_d > 0)
    d = ggx_d(cos_h, alpha) * ok
    g = ggx_g1(cos_i, alpha) * ggx_g1(cos_o, alpha)
    value = _schlick(f0, cos_d) * (d * g / (4.0 * np.maximum(cos_i, _TINY)))
    return value, d * cos_h / (4.0 * np.maximum(cos_d, _TINY))


def eval_bsdf(wi, wo, n, albedo, alpha, glossy, facing=False):
    """(value (3, n), pdf (n,)) of reflecting light arriving from unit wo towards wi (wi may
    have any length: only its direction matters). ``facing``: the caller knows that every wi
    is on the side n points to (a path tracer's live rays), so the diffuse lobe skips that
    test."""
    cos_o = dot(wo, n)
    pdf = np.maximum(cos_o, np.float32(0))
    pdf *= INV_PI
    if not facing:
        pdf *= dot(wi, n) > 0
    value = albedo * pdf
    if glossy is not None and glossy.any():
        g = np.flatnonzero(glossy)
        take = lambda x: x.take(g, axis=-1)  # noqa: E731
        vg, pdf[g] = _ggx(normalize(take(wi)), take(wo), take(n), take(albedo), take(alpha))
        for c in range(3):  # row by row: 2-D fancy assignment is slow
            value[c, g] = vg[c]
    return value, pdf


def sample_bsdf(wi, n, albedo, alpha, glossy, u1, u2):
    """Sample wo: (wo (3, n), weight (3, n), pdf (n,)); weight and pdf are 0 where it fails
    (weight may be ``albedo`` itself: read it, do not write it).

    wi may have any length. Diffuse directions are unnormalised (``cosine_hemisphere``: they
    never fail), glossy ones are unit vectors.
    """
    wo, pdf = cosine_hemisphere(n, u1, u2)
    weight = albedo  # f cos / pdf of cosine sampling; a copy only where glossy rows change
    if glossy is not None and glossy.any():
        weight = albedo.copy()
        g = np.flatnonzero(glossy)
        wig, ng, a, f0 = normalize(wi.take(g, axis=1)), n.take(g, axis=1), alpha[g], albedo.take(g, axis=1)
        h, _ = ggx_half_vector(ng, a, u1[g], u2[g])
        cos_d = dot(wig, h)
        wog = 2.0 * cos_d * h - wig
        cos_i, cos_o, cos_h = dot(wig, ng), dot(wog, ng), dot(h, ng)
        ok = (cos_i > 0) & (cos_o > 0) & (cos_d > 0)
        # value / pdf of the D(h) cos(theta_h) strategy: F G (wi.h) / (cos_i cos_h)
        gw = ggx_g1(cos_i, a) * ggx_g1(cos_o, a) * cos_d / np.maximum(cos_i * cos_h, _TINY)
        wg = _schlick(f0, cos_d) * (gw * ok)
        for c in range(3):
            wo[c, g], weight[c, g] = wog[c], wg[c]
        pdf[g] = ggx_d(cos_h, a) * cos_h / (4.0 * np.maximum(cos_d, _TINY)) * ok
    return wo, weight, pdf


def bsdf_eval(wi, wo, n, albedo, alpha, glossy):
    """``eval_bsdf`` for row vectors: wi, wo, n, albedo (n, 3) -> (value (n, 3), pdf (n,))."""
    value, pdf = eval_bsdf(wi.T, wo.T, n.T, albedo.T, alpha, glossy)
    return np.ascontiguousarray(value.T), pdf
