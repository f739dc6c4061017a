"""Sampling routines; each returns the sample together with its pdf (pbrt-v4 style).

Layout: vectors are component-first (3, n) float32 arrays ("structure of arrays"): numpy's
elementwise work and reductions over the 3 components are much faster this way than on
(n, 3) rows. Uniforms are (n,) float32 arrays in [0, 1).
"""

from __future__ import annotations

import numpy as np

INV_PI = np.float32(1.0 / np.pi)
TWO_PI = np.float32(2.0 * np.pi)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products of (3, n) vectors -> (n,) (either may be (3, 1), broadcast)."""
    if a.shape == b.shape:
        return np.einsum("ij,ij->j", a, b)  # one call: faster than three products
    if b.shape == (3, 1):  # one vector for all (one emitter's normal): also one call
        return np.einsum("ij,i->j", a, b[:, 0])
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def normalize(v: np.ndarray) -> np.ndarray:
    """(3, n) vectors scaled to unit length (zero vectors stay zero)."""
    return v * (1.0 / np.maximum(np.sqrt(dot(v, v)), np.float32(1e-30)))


def onb(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent and bitangent (3, n) of unit normals n (3, n).

    Duff et al., "Building an orthonormal basis, revisited", JCGT 6(1), 2017, listing 2.
    """
    sign = np.copysign(np.float32(1), n[2])  # the listing's copysignf
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    t = np.stack([1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0]])
    s = np.stack([b, sign + n[1] * n[1] * a, -n[1]])
    return t, s


def cosine_hemisphere(n: np.ndarray, u1: np.ndarray, u2: np.ndarray):
    """Cosine-weighted directions about unit normals n (3, n): (wo (3, n), pdf (n,) per sr).

    n + (a uniform point s on the unit sphere) is cosine-distributed about n (the construction
    of Shirley's "Ray Tracing in One Weekend"); it needs no tangent frame. ``wo`` is left
    unnormalised (rays need only a direction): |wo|^2 = 2 (1 + n.s) and cos(theta) =
    (1 + n.s) / |wo| = |wo| / 2, so pdf = cos(theta) / pi = |wo| / (2 pi). A zero ``wo``
    (s = -n, probability ~0) has pdf 0.
    """
    z = 1.0 - 2.0 * u1
    r = 2.0 * np.sqrt(u1 * (1.0 - u1))  # sqrt(1 - z^2)
    phi = TWO_PI * u2
    wo = np.empty_like(n)
    np.multiply(r, np.cos(phi), out=wo[0])
    np.multiply(r, np.sin(phi), out=wo[1])
    wo[2] = z
    wo += n
    return wo, np.sqrt(dot(wo, wo)) * np.float32(0.5 / np.pi)


def uniform_triangle(a: np.ndarray, e1: np.ndarray, e2: np.ndarray, u1: np.ndarray,
                     u2: np.ndarray) -> np.ndarray:
    """A uniform point (3, n) on each triangle (a, a + e1, a + e2) (3, n each); area pdf =
    1 / area. The square-root parameterisation (Pharr et al., PBR 4th ed., sec. A.5.5).
    """
    su = np.sqrt(u1)
    return a + (su * (1.0 - u2)) * e1 + (su * u2) * e2


def power_heuristic(pdf_a: np.ndarray, pdf_b: np.ndarray) -> np.ndarray:
    """Veach's power heuristic (beta = 2): pdf_a^2 / (pdf_a^2 + pdf_b^2), 0 when both are 0.

    Veach, "Robust Monte Carlo methods for light transport simulation", 1997, eq. 9.13.
    """
    a2 = pdf_a * pdf_a
    den = a2 + pdf_b * pdf_b
    return a2 / np.where(den > 0, den, np.float32(np.inf))


def ggx_d(cos_h: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX (Trowbridge-Reitz) normal distribution D(h) (Walter et al. 2007, eq. 33)."""
    a2 = alpha * alpha
    t = cos_h * cos_h * (a2 - 1.0) + 1.0
    return a2 / (np.float32(np.pi) * t * t) * (cos_h > 0)  # t >= min(1, a2) > 0


def ggx_g1(cos_v: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Smith masking G1 of GGX for a direction with cosine cos_v (Walter et al. 2007, eq. 34)."""
    c2 = np.maximum(cos_v * cos_v, np.float32(1e-12))
    return 2.0 / (1.0 + np.sqrt(1.0 + alpha * alpha * (1.0 - c2) / c2))


def ggx_half_vector(n: np.ndarray, alpha: np.ndarray, u1: np.ndarray, u2: np.ndarray):
    """Half vectors h (3, n) ~ D(h) cos(theta_h) about n: (h, pdf_h = D(h) cos(theta_h)).

    Walter et al., "Microfacet models for refraction through rough surfaces", 2007, eq. 35-36.
    """
    tan2 = alpha * alpha * u1 / np.maximum(1.0 - u1, np.float32(1e-7))
    cos_t = 1.0 / np.sqrt(1.0 + tan2)
    sin_t = np.sqrt(np.maximum(np.float32(0), 1.0 - cos_t * cos_t))
    phi = TWO_PI * u2
    t, s = onb(n)
    h = (sin_t * np.cos(phi)) * t + (sin_t * np.sin(phi)) * s + cos_t * n
    return h, ggx_d(cos_t, alpha) * cos_t
