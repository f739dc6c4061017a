"""Sampling routines; each returns the sample together with its pdf (pbrt-v4 style).

Vectors are (n, 3) float32 arrays, uniforms are (n,) float32 arrays in [0, 1).
"""

from __future__ import annotations

import numpy as np

INV_PI = np.float32(1.0 / np.pi)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (n, 3) arrays -> (n,)."""
    return np.einsum("ij,ij->i", a, b)


def normalize(v: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (zero rows stay zero)."""
    length = np.sqrt(dot(v, v))
    return v / np.maximum(length, 1e-30)[:, None]


def onb(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent and bitangent of unit normals n, (n, 3) each.

    Duff et al., "Building an orthonormal basis, revisited", JCGT 6(1), 2017, listing 2.
    """
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0).astype(np.float32)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    s = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t.astype(np.float32), s.astype(np.float32)


def cosine_hemisphere(n: np.ndarray, u1: np.ndarray, u2: np.ndarray):
    """Cosine-weighted direction about unit normals n: (wo (n, 3), pdf (n,) per steradian).

    Uses the fact that n + (a uniform point on the unit sphere), normalised, is
    cosine-distributed about n (Shirley's "Ray Tracing in One Weekend" construction), which
    needs no tangent frame. pdf = cos(theta) / pi.
    """
    z = 1.0 - 2.0 * u1
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.float32(2.0 * np.pi) * u2
    s = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    wo = normalize(n + s)
    return wo, np.maximum(dot(wo, n), 0.0) * INV_PI


def uniform_triangle(a: np.ndarray, b: np.ndarray, c: np.ndarray, u1: np.ndarray,
                     u2: np.ndarray) -> np.ndarray:
    """A uniform point on each triangle (a, b, c), (n, 3); its area pdf is 1 / area.

    pbrt-v4's square-root parameterisation (Physically Based Rendering, 4th ed., eq. 6.2 ff).
    """
    su = np.sqrt(u1)
    b0 = (1.0 - su)[:, None]
    b1 = (su * (1.0 - u2))[:, None]
    return b0 * a + b1 * b + (1.0 - b0 - b1) * c


def power_heuristic(pdf_a: np.ndarray, pdf_b: np.ndarray) -> np.ndarray:
    """Veach's power heuristic (beta = 2): pdf_a^2 / (pdf_a^2 + pdf_b^2), 0 when both are 0.

    Veach, "Robust Monte Carlo methods for light transport simulation", 1997, eq. 9.13.
    """
    a2 = pdf_a * pdf_a
    den = a2 + pdf_b * pdf_b
    return np.where(den > 0, a2 / np.where(den > 0, den, 1.0), 0.0).astype(np.float32)


def ggx_d(cos_h: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """GGX / Trowbridge-Reitz normal distribution D(h) for cos(theta_h) (Walter et al. 2007, eq. 33)."""
    a2 = alpha * alpha
    c2 = cos_h * cos_h
    t = c2 * (a2 - 1.0) + 1.0
    return np.where(cos_h > 0, a2 / (np.float32(np.pi) * t * t), 0.0).astype(np.float32)


def ggx_g1(cos_v: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Smith masking G1 for GGX (Walter et al. 2007, eq. 34), cos_v = cos of the direction."""
    c2 = np.maximum(cos_v * cos_v, 1e-12)
    tan2 = (1.0 - c2) / c2
    return (2.0 / (1.0 + np.sqrt(1.0 + alpha * alpha * tan2))).astype(np.float32)


def ggx_half_vector(n: np.ndarray, alpha: np.ndarray, u1: np.ndarray, u2: np.ndarray):
    """Half vector h ~ D(h) cos(theta_h) about n: (h (n, 3), pdf_h (n,) = D(h) cos(theta_h)).

    Walter et al., "Microfacet models for refraction through rough surfaces", EGSR 2007, eq. 35-36.
    """
    tan2 = alpha * alpha * u1 / np.maximum(1.0 - u1, 1e-7)
    cos_t = 1.0 / np.sqrt(1.0 + tan2)
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    phi = np.float32(2.0 * np.pi) * u2
    t, s = onb(n)
    h = (sin_t * np.cos(phi))[:, None] * t + (sin_t * np.sin(phi))[:, None] * s + cos_t[:, None] * n
    return h.astype(np.float32), ggx_d(cos_t, alpha) * cos_t
