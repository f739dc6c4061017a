"""Direct light from many lights: NEE, RIS and ReSTIR DI, vectorised over pixels.

Estimators of the direct light L = int_A f_r Le V G dA at N shading points (a flattened
G-buffer), each returning (N, 3) radiance:

- ``nee``: one light point from a selection strategy (uniform / area / power), f V / p.
- ``ris``: resampled importance sampling (Talbot et al. 2005; Bitterli et al. 2020, Eq. 6):
  M candidates from the source pdf p, one kept by weight p_hat / p, estimate f(y) V(y) W with
  W = w_sum / (M p_hat(y)).
- ``ReSTIR``: ReSTIR DI (Bitterli et al. 2020, Alg. 5): RIS, a visibility test of the kept
  sample (W = 0 when shadowed), temporal reuse of the previous frame's reservoir at the
  reprojected pixel (its M clamped to ``m_clamp`` x M), and ``iterations`` passes of spatial
  reuse from k random neighbours within a radius. ``unbiased=False`` normalises by the
  summed M (Eq. 7, biased: neighbours' targets differ); ``unbiased=True`` uses the 1/Z
  weights of Alg. 6, where Z counts only the inputs whose target *with visibility* (one
  shadow ray per input) is positive at the chosen sample. Both forms reject neighbours whose
  depth differs by > 10% or whose normal differs by > 25 degrees.

The target p_hat (``target``) is the unshadowed Le G times the BSDF lobe without the point's
constant factors: luminance(Le) cos_i cos_l / d^2 at Lambertian points (their albedo / pi is
the same for every sample of an owner, so it changes no resampling decision and no W; Eq. 6
is invariant to a constant factor of p_hat), and luminance(f_r cos_i Le) cos_l / d^2 at the
points marked ``specular``. Every reuse step is one vectorised pass over (N, inputs) arrays:
one gather per field, one evaluation of the target, one resampling (``Reservoirs.resample``)
and, for the unbiased form, one batch of shadow rays.

``visible(p, n, x, nx) -> (K,) bool`` is the caller's shadow-ray query between points p
(normals n) and light points x (normals nx); the caller owns the ray offsets. Reservoir
samples are dict(tri (N,) int32, x (3, N) float32): a light triangle and a point on it;
resampling runs component-first ((3, K, N) arrays: contiguous rows for every operation).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Optional

import numpy as np

from .light_select import LightSet, luminance
from .reservoir import Reservoirs

__all__ = ["ShadingPoints", "contribution", "target", "nee", "ris", "shade", "ReSTIRConfig",
           "ReSTIR", "ReuseHistory", "lambert"]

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
      specular: (N,) bool or None: points whose BSDF is not Lambertian, where ``target``
        evaluates ``bsdf`` (None: none).
    """

    p: np.ndarray
    n: np.ndarray
    wo: np.ndarray
    albedo: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    extra: dict = dataclasses.field(default_factory=dict)
    bsdf: Callable = lambert
    specular: Optional[np.ndarray] = None

    def __len__(self) -> int:
        return self.p.shape[0]

    @functools.cached_property
    def pc(self) -> np.ndarray:
        """(3, N) float32 positions, component-first (the resampling passes' layout)."""
        return np.ascontiguousarray(self.p.T, np.float32)

    @functools.cached_property
    def nc(self) -> np.ndarray:
        """(3, N) float32 normals, component-first."""
        return np.ascontiguousarray(self.n.T, np.float32)

    def take(self, idx: np.ndarray) -> "ShadingPoints":
        """The points at integer indices ``idx`` (K,)."""
        return ShadingPoints(self.p[idx], self.n[idx], self.wo[idx], self.albedo[idx],
                             self.depth[idx], self.valid[idx],
                             {k: v[idx] for k, v in self.extra.items()}, self.bsdf,
                             None if self.specular is None else self.specular[idx])


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis (length 3) of row vectors."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def light_fields(lights: LightSet, y: dict) -> dict:
    """A reservoir sample dict(tri (N,), x (3, N)) as rows x, n, Le (N, 3) of ``contribution``."""
    return {"x": y["x"].T.astype(np.float64), "n": lights.normal[y["tri"]],
            "Le": lights.Le[y["tri"]]}


def contribution(pts: ShadingPoints, y: dict) -> np.ndarray:
    """Unshadowed f_r(wo, wi) Le cos_i cos_l / d^2 of light points y at pts, (N, 3).

    The integrand of the area form of the direct-lighting integral without V (Bitterli et al.
    2020, Sec. 3); zero for invalid points, back-facing light points and directions below the
    surface. ``y``: dict x (N, 3), n (N, 3), Le (N, 3).
    """
    d = y["x"] - pts.p
    d2 = _dot(d, d)
    inv = 1.0 / np.sqrt(np.maximum(d2, 1e-30))
    wi = d * inv[:, None]
    cos_i = _dot(pts.n, wi)
    cos_l = -_dot(y["n"], wi)
    g = np.where(pts.valid & (cos_i > 0) & (cos_l > 0) & (d2 > 1e-30), cos_l * inv * inv, 0.0)
    return pts.bsdf(pts, wi) * y["Le"] * g[:, None]  # bsdf carries cos_i


def _owners(pts: ShadingPoints, shape: tuple, owner: Optional[np.ndarray]):
    """(p (3, ...), n (3, ...), valid (...)) of the owners: pts[owner], or, for owner None,
    point i broadcast along the leading axes of ``shape`` (whose last axis is N)."""
    if owner is None:
        lead = (1,) * (len(shape) - 1) + (len(pts),)
        return pts.pc.reshape((3,) + lead), pts.nc.reshape((3,) + lead), pts.valid.reshape(lead)
    return pts.pc.take(owner, axis=1), pts.nc.take(owner, axis=1), pts.valid.take(owner)


def target(pts: ShadingPoints, lights: LightSet, tri: np.ndarray, x: np.ndarray,
           owner: Optional[np.ndarray] = None) -> np.ndarray:
    """The resampling target p_hat (...) of light points tri (...), x (3, ...) (module doc).

    ``owner`` (...) int: the index in ``pts`` of each light point's owner; None: the last
    axis of ``tri`` is the point index (leading axes: candidates or inputs per point).
    """
    p, n, valid = _owners(pts, tri.shape, owner)
    d = x - p
    cos_i = (d * n).sum(axis=0)  # unnormalised: |d| cos
    cos_l = -(d * lights.normalc.take(tri, axis=1)).sum(axis=0)
    d2 = (d * d).sum(axis=0)
    np.maximum(cos_l, 0, out=cos_l)
    lum = lights.lum32.take(tri)
    out = lum * cos_l
    out *= np.maximum(cos_i, 0)
    out /= np.maximum(d2 * d2, np.float32(1e-30))
    out *= valid
    if pts.specular is None or not pts.specular.any():
        return out
    own = (np.broadcast_to(np.arange(len(pts)), tri.shape) if owner is None else owner)
    s = np.flatnonzero(pts.specular.take(own) & valid & (cos_l > 0))
    if len(s):
        own = own.reshape(-1).take(s)
        ds, d2s = d.reshape(3, -1).take(s, axis=1).T, d2.reshape(-1).take(s)
        r = np.sqrt(np.maximum(d2s, 1e-30))
        f = luminance(pts.bsdf(pts.take(own), ds / r[:, None]))
        out.reshape(-1)[s] = lum.reshape(-1)[s] * f * cos_l.reshape(-1)[s] / (d2s * r)
    return out


def _visible_where(visible: Optional[Visibility], p, n, x, nl, mask: np.ndarray) -> np.ndarray:
    """visible(...) where ``mask`` (...), False elsewhere; p, n, x, nl are component-first
    (3, ...) broadcastable to mask's shape. Shadow rays are traced only where mask holds.
    ``visible=None``: unshadowed (V = 1)."""
    if visible is None:
        return mask.copy()
    out = np.zeros(mask.shape, bool)
    i = np.flatnonzero(mask)
    if len(i):
        f = lambda a: np.broadcast_to(a, (3,) + mask.shape).reshape(3, -1).take(i, axis=1).T  # noqa: E731
        out.reshape(-1)[i] = np.asarray(visible(f(p), f(n), f(x), f(nl)), bool)
    return out


def nee(pts: ShadingPoints, lights: LightSet, strategy: str, rng: np.random.Generator,
        visible: Optional[Visibility]) -> np.ndarray:
    """One-sample next-event estimate f V / p with light selection ``strategy``, (N, 3)."""
    y, pdf = lights.sample(strategy, rng.random((len(pts), 4)))
    f = contribution(pts, y)
    v = _visible_where(visible, pts.p.T, pts.n.T, y["x"].T, y["n"].T, luminance(f) > 0)
    return np.where(v[:, None], f / pdf[:, None], 0.0)


def ris(pts: ShadingPoints, lights: LightSet, m: int, source: str,
        rng: np.random.Generator) -> Reservoirs:
    """M candidates x_i ~ source per point, resampled in one pass into a reservoir; W set
    (Eq. 6). Uniforms: (N, 4M) for the candidates, then (N,) for the choice."""
    n = len(pts)
    u = rng.random((n, 4 * m)).T.reshape(m, 4, n).transpose(1, 0, 2)  # (4, M, N)
    tri, x, pdf = lights.points(source, u)
    ph = target(pts, lights, tri, x)
    r = Reservoirs.resample({"tri": tri, "x": x}, ph / pdf, ph, np.full(n, float(m)),
                            rng.random(n))
    r.finalize()
    return r


def shade(pts: ShadingPoints, r: Reservoirs, lights: LightSet, visible: Optional[Visibility],
          keep_visibility: bool = True, seen: Optional[np.ndarray] = None) -> np.ndarray:
    """f(y) V(y) W of each reservoir's sample, (N, 3).

    ``keep_visibility`` also sets W = 0 in ``r`` where y is shadowed: the visibility reuse of
    Bitterli et al. 2020, Alg. 5, which makes ``r`` a contribution weight for the target with
    visibility (what the unbiased reuse of later passes and frames assumes). ``seen`` (N,)
    bool: V(y) already known (no shadow rays are traced).
    """
    if seen is None:
        seen = _visible_where(visible, pts.pc, pts.nc, r.sample["x"],
                              lights.normalc.take(r.sample["tri"], axis=1), r.W > 0)
    w = r.W * seen
    if keep_visibility:
        r.W = w
    out = np.zeros((len(pts), 3))
    i = np.flatnonzero(w > 0)  # the BSDF is evaluated only where the estimate is not 0
    y = light_fields(lights, {k: v.take(i, axis=-1) for k, v in r.sample.items()})
    out[i] = contribution(pts.take(i), y) * w[i, None]
    return out


def similar(a: ShadingPoints, b: ShadingPoints, j: np.ndarray, depth_tol: float,
            normal_tol_deg: float) -> np.ndarray:
    """(K, N) neighbour test of points a against b[j] (j: (K, N)): depth within ``depth_tol``
    (relative), normals within ``normal_tol_deg``, both valid (else the input is rejected)."""
    dz = np.abs(b.depth.take(j) - a.depth) <= depth_tol * np.abs(a.depth)
    dn = (b.nc.take(j, axis=1) * a.nc[:, None]).sum(axis=0)
    return (dn >= np.cos(np.radians(normal_tol_deg))) & dz & b.valid.take(j) & a.valid


def spatial_neighbours(rng: np.random.Generator, x, y, base, shape: tuple[int, int], k: int,
                       radius: float) -> tuple[np.ndarray, np.ndarray]:
    """k random pixels per point within ``radius`` px, uniform over the disc (Bitterli et al.
    2020, Sec. 4): (j, inside), each (k, N), j the neighbours' flat indices (clipped to the
    image), inside False where a draw fell off the image or on the point itself."""
    h, w = shape
    u = rng.random((len(x), 2 * k)).T  # (2k, N)
    rad = radius * np.sqrt(u[:k])
    phi = 2 * np.pi * u[k:]
    nx = np.rint(x + rad * np.cos(phi)).astype(np.int64)
    ny = np.rint(y + rad * np.sin(phi)).astype(np.int64)
    inside = (nx >= 0) & (nx < w) & (ny >= 0) & (ny < h) & ((nx != x) | (ny != y))
    return base + np.clip(ny, 0, h - 1) * w + np.clip(nx, 0, w - 1), inside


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


class ReuseHistory:
    """What the reuse of one frame leaves the next (the reservoirs and points of the last frame,
    ``prev``), and the geometric similarity test of its configuration (``depth_tol``,
    ``normal_tol_deg``). Points come as S chains of an H x W image, flattened chain-major
    (index = c*H*W + pixel)."""

    def __init__(self, config, shape: tuple[int, int], chains: int = 1):
        self.config = config
        self.shape = tuple(shape)
        self.chains = chains
        self.prev: Optional[tuple[Reservoirs, ShadingPoints]] = None

    def reset(self) -> None:
        self.prev = None

    def _similar(self, a: ShadingPoints, b: ShadingPoints, j: np.ndarray) -> np.ndarray:
        return similar(a, b, j, self.config.depth_tol, self.config.normal_tol_deg)


class ReSTIR(ReuseHistory):
    """ReSTIR DI over a sequence of frames (``ReSTIRConfig``); holds the reservoirs a frame
    leaves the next. Chains are independent reservoirs per pixel (the lecture's "a small number
    of independent reservoirs at each pixel"); spatial reuse stays within a chain.
    """

    def _reuse(self, pts: ShadingPoints, r: Reservoirs, src: Reservoirs,
               src_pts: ShadingPoints, j: np.ndarray, mask: np.ndarray, lights: LightSet,
               visible: Optional[Visibility], rng, cap: Optional[float] = None):
        """One reuse step: each point's own reservoir r and K inputs src[j] (j, mask: (K, N))
        resampled into one (Bitterli et al. 2020, Alg. 4, or Alg. 6 when unbiased).

        Returns (reservoirs, seen): seen (N,) bool is V(y) at the point when the unbiased
        form traced it (else None). ``cap``: inputs' M clamped to it (temporal history).
        """
        m_in = src.M.take(j) if cap is None else np.minimum(src.M.take(j), cap)
        m_in *= mask
        tri = np.concatenate([r.sample["tri"][None], src.sample["tri"].take(j)])
        x = np.concatenate([r.sample["x"][:, None], src.sample["x"].take(j, axis=1)], axis=1)
        ms = np.concatenate([r.M[None], m_in])
        ws = np.concatenate([r.W[None], src.W.take(j) * mask])
        ph = target(pts, lights, tri, x)
        out = Reservoirs.resample({"tri": tri, "x": x}, ph * ws * ms, ph, ms.sum(axis=0),
                                  rng.random(len(pts)))
        if not self.config.unbiased:
            out.finalize()
            return out, None
        # 1/Z: the summed M of the inputs whose target with visibility is positive at y
        y_tri, y_x = out.sample["tri"], out.sample["x"]
        nl = lights.normalc.take(y_tri, axis=1)
        seen = _visible_where(visible, pts.pc, pts.nc, y_x, nl, out.p_hat > 0)
        ph_o = target(src_pts, lights, np.broadcast_to(y_tri, j.shape),
                      np.broadcast_to(y_x[:, None], (3,) + j.shape), owner=j)
        ok = mask & (out.w_sum > 0) & (ph_o > 0)
        ok = _visible_where(visible, src_pts.pc.take(j, axis=1), src_pts.nc.take(j, axis=1),
                            y_x[:, None], nl[:, None], ok)
        out.finalize(seen * r.M + (ok * m_in).sum(axis=0))
        # The next pass's Z assumes each input is a contribution weight for its target *with*
        # visibility, so a sample shadowed at its owner must carry W = 0 (as after Alg. 5's
        # visibility reuse); without this, two spatial passes come out too bright.
        out.W *= seen
        return out, seen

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
        # visibility reuse of the initial candidate: W = 0 if shadowed
        seen = _visible_where(visible, pts.pc, pts.nc, r.sample["x"],
                              lights.normalc.take(r.sample["tri"], axis=1), r.W > 0)
        r.W *= seen
        i = np.arange(n)
        pix = i % (h * w)
        base, x, y = i - pix, pix % w, pix // w

        if c.temporal and self.prev is not None:
            prev_r, prev_pts = self.prev
            mv = np.zeros((h * w, 2)) if motion is None else np.asarray(motion, np.float64)
            mv = np.tile(mv, (n // len(mv), 1))
            px = np.rint(x + mv[:, 0]).astype(np.int64)
            py = np.rint(y + mv[:, 1]).astype(np.int64)
            inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
            j = (base + np.clip(py, 0, h - 1) * w + np.clip(px, 0, w - 1))[None]
            mask = inside & self._similar(pts, prev_pts, j)
            r, seen = self._reuse(pts, r, prev_r, prev_pts, j, mask, lights, visible, rng,
                                  cap=c.m_clamp * c.M)

        if c.spatial and c.k > 0:
            for _ in range(c.iterations):
                j, inside = spatial_neighbours(rng, x, y, base, (h, w), c.k, c.radius)
                mask = inside & self._similar(pts, pts, j)
                r, seen = self._reuse(pts, r, r, pts, j, mask, lights, visible, rng)

        # The biased form keeps W of a shadowed final sample, as Alg. 5 does: zeroing it while
        # its M (up to 20x) stays would darken the next frame's temporal reuse.
        out = shade(pts, r, lights, visible, keep_visibility=c.unbiased, seen=seen)
        self.prev = (r, pts)
        return out
