"""Direct lighting from many lights: NEE, RIS and ReSTIR DI, vectorised over pixels.

Estimators of the direct light L = int_A f_r Le V G dA at N shading points (a flattened
G-buffer), each returning (N, 3) radiance:

- ``nee``: one light point from a selection strategy (uniform / area / power), f V / p.
- ``ris``: resampled importance sampling (Talbot et al. 2005; Bitterli et al. 2020, Eq. 6):
  M candidates from the source pdf p, target p_hat = luminance of the unshadowed f_r Le G,
  one kept by a weighted reservoir, estimate f(y) V(y) W with W = w_sum / (M p_hat(y)).
- ``ReSTIR``: ReSTIR DI (Bitterli et al. 2020, Alg. 5): RIS with M = 32 candidates, a
  visibility test of the kept sample (W = 0 when shadowed), temporal reuse of the previous
  frame's reservoir at the reprojected pixel (its M clamped to 20x the current), and n
  iterations of spatial reuse from k random neighbours within a radius. ``unbiased=False``
  normalises by the summed M (Eq. 7, biased: neighbours' targets differ); ``unbiased=True``
  uses the 1/Z weights of Alg. 6, where Z counts only the inputs whose target *with
  visibility* (one shadow ray per input) is positive at the chosen sample. Both forms reject
  neighbours whose depth differs by > 10% or whose normal differs by > 25 degrees.

``visible(p, n, x, nx) -> (N,) bool`` is the caller's shadow-ray query between points p
(normals n) and light points x (normals nx); the caller owns the ray offsets.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np

from .light_select import LightSet, luminance
from .reservoir import Reservoirs

__all__ = ["ShadingPoints", "contribution", "nee", "ris", "shade", "ReSTIRConfig", "ReSTIR",
           "lambert"]

Visibility = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def lambert(pts: "ShadingPoints", wi: np.ndarray) -> np.ndarray:
    """Lambertian f_r cos(theta_i) = albedo / pi * max(n.wi, 0), (N, 3)."""
    return pts.albedo * (np.maximum(np.einsum("ij,ij->i", pts.n, wi), 0.0) / np.pi)[:, None]


@dataclasses.dataclass
class ShadingPoints:
    """N first-hit points: a flattened G-buffer.

    Attributes:
      p, n, wo: (N, 3) position, unit shading normal, unit direction towards the camera.
      albedo: (N, 3) diffuse reflectance (read by ``bsdf``).
      depth: (N,) camera-space z (for the neighbour rejection test).
      valid: (N,) bool, True where there is a non-emissive surface to shade.
      extra: dict of (N, ...) material arrays a non-Lambertian ``bsdf`` reads.
      bsdf: f(pts, wi) -> (N, 3) f_r(wo, wi) cos(theta_i) for unit directions wi to the light
        (the tracer's ``bsdf_eval`` value; zero below the surface).
    """

    p: np.ndarray
    n: np.ndarray
    wo: np.ndarray
    albedo: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    extra: dict = dataclasses.field(default_factory=dict)
    bsdf: Callable = lambert

    def __len__(self) -> int:
        return self.p.shape[0]

    def take(self, idx: np.ndarray) -> "ShadingPoints":
        """The points at integer indices ``idx`` (K,)."""
        return ShadingPoints(self.p[idx], self.n[idx], self.wo[idx], self.albedo[idx],
                             self.depth[idx], self.valid[idx],
                             {k: v[idx] for k, v in self.extra.items()}, self.bsdf)


def contribution(pts: ShadingPoints, y: dict) -> np.ndarray:
    """Unshadowed f_r(wo, wi) Le cos_i cos_l / d^2 of light points y at pts, (N, 3).

    The integrand of the area form of the direct-lighting integral without V (the target
    function of Bitterli et al. 2020, Sec. 3); zero for invalid points, back-facing light
    points and directions below the surface.
    """
    d = y["x"] - pts.p
    d2 = np.einsum("ij,ij->i", d, d)
    inv = 1.0 / np.sqrt(np.maximum(d2, 1e-30))
    wi = d * inv[:, None]
    cos_i = np.einsum("ij,ij->i", pts.n, wi)
    cos_l = -np.einsum("ij,ij->i", y["n"], wi)
    g = np.where(pts.valid & (cos_i > 0) & (cos_l > 0) & (d2 > 1e-30), cos_l * inv * inv, 0.0)
    return pts.bsdf(pts, wi) * y["Le"] * g[:, None]  # bsdf carries cos_i


def _vis(visible: Optional[Visibility], pts: ShadingPoints, y: dict) -> np.ndarray:
    if visible is None:  # unshadowed mode: V = 1 (for the effective-sample-count check)
        return np.ones(len(pts), bool)
    return np.asarray(visible(pts.p, pts.n, y["x"], y["n"]), bool)


def nee(pts: ShadingPoints, lights: LightSet, strategy: str, rng: np.random.Generator,
        visible: Optional[Visibility]) -> np.ndarray:
    """One-sample next-event estimate f V / p with light selection ``strategy``, (N, 3)."""
    y, pdf = lights.sample(strategy, rng.random((len(pts), 4)))
    f = contribution(pts, y)
    v = _vis(visible, pts, y) & (luminance(f) > 0)
    return np.where(v[:, None], f / pdf[:, None], 0.0)


def ris(pts: ShadingPoints, lights: LightSet, m: int, source: str,
        rng: np.random.Generator) -> Reservoirs:
    """Stream M candidates x_i ~ source into one reservoir per point; W set (Eq. 6)."""
    n = len(pts)
    r = None
    for _ in range(m):
        y, pdf = lights.sample(source, rng.random((n, 4)))
        ph = luminance(contribution(pts, y))
        if r is None:
            r = Reservoirs.empty(n, y)
        r.update(y, ph / pdf, ph, rng.random(n))
    r.finalize()
    return r


def shade(pts: ShadingPoints, r: Reservoirs, visible: Optional[Visibility],
          keep_visibility: bool = True) -> np.ndarray:
    """f(y) V(y) W of each reservoir's sample, (N, 3).

    ``keep_visibility`` also sets W = 0 in ``r`` where y is shadowed: the visibility reuse of
    Bitterli et al. 2020, Alg. 5, which makes ``r`` a contribution weight for the target with
    visibility (what the unbiased reuse of later passes and frames assumes).
    """
    f = contribution(pts, r.sample)
    v = _vis(visible, pts, r.sample)
    w = np.where(v, r.W, 0.0)
    if keep_visibility:
        r.W = w
    return f * w[:, None]


@dataclasses.dataclass(frozen=True)
class ReSTIRConfig:
    """Static configuration of ReSTIR DI (defaults: Bitterli et al. 2020, Sec. 6)."""

    M: int = 32
    source: str = "power"
    temporal: bool = True
    spatial: bool = True
    k: int = 5
    radius: float = 30.0
    iterations: int = 2
    m_clamp: float = 20.0
    unbiased: bool = False
    depth_tol: float = 0.1
    normal_tol_deg: float = 25.0


class ReSTIR:
    """ReSTIR DI over a sequence of frames; holds the reservoirs a frame leaves the next.

    Points come as S chains of an H x W image, flattened chain-major (index = c*H*W + pixel):
    chains are independent reservoirs per pixel (the lecture's "a small number of
    independent reservoirs at each pixel"); spatial reuse stays within a chain.
    """

    def __init__(self, config: ReSTIRConfig, shape: tuple[int, int], chains: int = 1):
        self.config = config
        self.shape = tuple(shape)
        self.chains = chains
        self.prev: Optional[tuple[Reservoirs, ShadingPoints]] = None

    def reset(self) -> None:
        self.prev = None

    # -- helpers -------------------------------------------------------------------------
    def _similar(self, a: ShadingPoints, b: ShadingPoints) -> np.ndarray:
        """Neighbour test (both forms): depth within 10%, normals within 25 degrees."""
        c = self.config
        dz = np.abs(a.depth - b.depth) <= c.depth_tol * np.abs(a.depth)
        dn = np.einsum("ij,ij->i", a.n, b.n) >= np.cos(np.radians(c.normal_tol_deg))
        return a.valid & b.valid & dz & dn

    def _combine(self, pts: ShadingPoints, inputs: list, visible: Optional[Visibility],
                 rng: np.random.Generator) -> Reservoirs:
        """Resample one output per point from inputs [(reservoirs, owner points, mask)].

        Bitterli et al. 2020 Alg. 4 (biased, Z = sum M) or Alg. 6 (unbiased, 1/Z). The first
        input must be the canonical one: the points' own reservoirs.
        """
        n = len(pts)
        out = Reservoirs.empty(n, inputs[0][0].sample)
        for r, _, mask in inputs:
            out.merge(r, luminance(contribution(pts, r.sample)), rng.random(n), mask)
        if not self.config.unbiased:
            out.finalize()
            return out
        z = np.zeros(n)
        for i, (r, owner, mask) in enumerate(inputs):
            ok = mask & (luminance(contribution(owner, out.sample)) > 0)
            ok &= _vis(visible, owner, out.sample)
            z += np.where(ok, r.M, 0.0)
            if i == 0:
                seen_here = ok
        out.finalize(z)
        # The next pass's Z assumes each input is a contribution weight for its target *with*
        # visibility, so a sample shadowed at its owner must carry W = 0 (as after Alg. 5's
        # visibility reuse); without this, two spatial passes come out ~17% too bright.
        out.W = np.where(seen_here, out.W, 0.0)
        return out

    def _pixel_xy(self, n_total: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, w = self.shape
        i = np.arange(n_total)
        pix = i % (h * w)
        return i - pix, pix % w, pix // w  # chain base offset, x, y

    # -- one frame -----------------------------------------------------------------------
    def frame(self, pts: ShadingPoints, lights: LightSet, rng: np.random.Generator,
              visible: Optional[Visibility], motion: Optional[np.ndarray] = None
              ) -> np.ndarray:
        """Direct light at every point for this frame, (S*H*W, 3); updates the state.

        Args:
          pts: S*H*W shading points (chain-major).
          motion: (H*W, 2) or (S*H*W, 2) offset in pixels from each pixel (each path) to
            where its first hit was in the previous frame (None: zero motion).
        """
        c = self.config
        h, w = self.shape
        n = len(pts)
        if n != self.chains * h * w:
            raise ValueError(f"ReSTIR got {n} points for {self.chains} chains of {h}x{w}")
        r = ris(pts, lights, c.M, c.source, rng)
        shade(pts, r, visible)  # visibility reuse of the initial candidate: W = 0 if shadowed
        base, x, y = self._pixel_xy(n)

        if c.temporal and self.prev is not None:
            prev_r, prev_pts = self.prev
            mv = np.zeros((h * w, 2)) if motion is None else np.asarray(motion, np.float64)
            mv = np.tile(mv, (n // len(mv), 1))
            px = np.rint(x + mv[:, 0]).astype(np.int64)
            py = np.rint(y + mv[:, 1]).astype(np.int64)
            inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
            j = base + np.clip(py, 0, h - 1) * w + np.clip(px, 0, w - 1)
            q, q_pts = prev_r.take(j), prev_pts.take(j)
            q.M = np.minimum(q.M, c.m_clamp * r.M)
            mask = inside & self._similar(pts, q_pts)
            r = self._combine(pts, [(r, pts, np.ones(n, bool)), (q, q_pts, mask)], visible, rng)

        if c.spatial:
            for _ in range(c.iterations):
                inputs = [(r, pts, np.ones(n, bool))]
                for _ in range(c.k):
                    rad = c.radius * np.sqrt(rng.random(n))
                    phi = 2 * np.pi * rng.random(n)
                    nx = np.rint(x + rad * np.cos(phi)).astype(np.int64)
                    ny = np.rint(y + rad * np.sin(phi)).astype(np.int64)
                    inside = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h) & ((nx != x) | (ny != y))
                    j = base + np.clip(ny, 0, h - 1) * w + np.clip(nx, 0, w - 1)
                    nb_pts = pts.take(j)
                    inputs.append((r.take(j), nb_pts, inside & self._similar(pts, nb_pts)))
                r = self._combine(pts, inputs, visible, rng)

        # The biased form keeps W of a shadowed final sample, as Alg. 5 does: zeroing it while
        # its M (up to 20x) stays would darken the next frame's temporal reuse.
        out = shade(pts, r, visible, keep_visibility=c.unbiased)
        self.prev = (r, pts)
        return out
