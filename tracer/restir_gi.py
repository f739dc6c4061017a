"""ReSTIR GI: resampling the first bounce of indirect light (Ouyang et al. 2021).

"ReSTIR GI: Path Resampling for Real-Time Path Tracing" (HPG 2021). At every pixel's first
vertex x_v the path tracer's own first BSDF sample is the initial candidate: the ray from x_v
to the second vertex x_s, and the radiance L reflected at x_s towards x_v, estimated by the
path tracer from x_s on (NEE and MIS at every later vertex, ``integrator.trace``'s record).
A sample y = (x_s, n_s, L) is shared between pixels by *reconnection*: another first vertex
x_r sees x_s in the direction of x_s - x_r.

- Target (Sec. 4.1 uses the luminance of L; here the full integrand of the first bounce):
  p_hat_r(y) = luminance(f_r(x_r, w_o, w_rs) cos theta_r L), 0 where x_r is behind the
  sample's surface. Initial RIS weight: p_hat / p_bsdf(w) (one candidate, M = 1), so a
  reservoir that reuses nothing gives the path tracer's indirect estimate exactly.
- Reuse (Alg. 3-4): a reservoir of owner q enters the resampling at r with weight
  p_hat_r(y) W_q M_q |J_{q->r}(y)|, where the Jacobian of the reconnection is the ratio of
  solid angles at the two first vertices (``reconnection_jacobian``, Eq. 11). Temporal reuse
  takes the previous frame's reservoir at the reprojected pixel (M clamped to ``m_clamp``;
  points whose depth or normal differ, or that fall outside the image, are disocclusions and
  keep only their own sample); spatial reuse takes k random neighbours within a radius.
- ``unbiased=True``: balance-heuristic MIS weights over the inputs, with visibility
  (``ReSTIRGI._reuse_mis``; ``mis=False``: the 1/Z normalisation of Bitterli et al. 2020,
  Alg. 6, where Z sums the M of the inputs whose target at y is positive and that see x_s);
  a sample is shaded only if x_r sees x_s. ``unbiased=False``: Z = sum M and no shadow rays
  (reconnections through walls leak light: the biased form).
- Samples whose L depends on the direction (a glossy x_s) or is not known in every colour
  channel (a first-vertex throughput with a zero channel) are not reused at other points.

The reservoirs follow ``tracer.reservoir`` (fields on the last axis) and the S samples of a
pixel are independent chains, as in ``tracer.restir``. ``tracer.gi_paths`` traces the
initial samples and runs this on the tracer's frames.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from .light_select import luminance
from .reservoir import Reservoirs
from .restir import ReuseHistory, ShadingPoints, spatial_neighbours

__all__ = ["EQUAL_TIME", "GIConfig", "ReSTIRGI", "reconnection_jacobian", "gi_target",
           "Samples", "new_restir_gi"]


@dataclasses.dataclass(frozen=True)
class GIConfig:
    """Static configuration of ReSTIR GI; the defaults are the unbiased form's equal-time
    settings (``EQUAL_TIME``): temporal history clamped to M = 5, one spatial pass of one
    neighbour within 3 px."""

    temporal: bool = True
    spatial: bool = True
    k: int = 1
    radius: float = 3.0
    iterations: int = 1
    m_clamp: float = 5.0
    unbiased: bool = True
    mis: bool = True
    max_jacobian: float = 10.0  # the biased form rejects reconnections with |J| beyond it
    depth_tol: float = 0.1
    normal_tol_deg: float = 25.0


# The spatial reuse of each form (keyed by ``unbiased``) that did best at equal time against
# path tracing, on the still and the moving camera, in ``python -m studies.restir_gi --scan``
# (studies/results/restir_gi_scan_*.md), with a history clamped to M = 5 (a longer one lost,
# the unbiased form most; Ouyang et al. 2021, Sec. 5, clamp at 30): close neighbours (those
# farther off see other light), one for the unbiased form, whose MIS weights cost K (K + 2)
# shadow rays per point for K neighbours, three for the biased one, which traces none and
# whose reconnections with |J| beyond 3 (not 10) are rejected (fewer fireflies).
EQUAL_TIME = {True: {"k": 1, "radius": 3.0},
              False: {"k": 3, "radius": 2.0, "max_jacobian": 3.0}}


@dataclasses.dataclass
class Samples:
    """N initial samples of the first bounce (one per path).

    Attributes:
      xs, ns: (3, N) float32 second vertex and its unit normal.
      L: (3, N) float32 radiance reflected at xs towards the first vertex.
      pdf: (N,) solid-angle pdf of the first vertex's BSDF sample.
      ok: (N,) bool: a second vertex exists.
      reusable: (N,) bool: L is the same seen from any point (diffuse xs, every channel known).
    """

    xs: np.ndarray
    ns: np.ndarray
    L: np.ndarray
    pdf: np.ndarray
    ok: np.ndarray
    reusable: np.ndarray


def reconnection_jacobian(x_new: np.ndarray, x_old: np.ndarray, xs: np.ndarray,
                          ns: np.ndarray) -> np.ndarray:
    """|J| = d omega_new / d omega_old of reconnecting sample point xs (normal ns) from the
    first vertex x_old to x_new: (cos phi_new / cos phi_old) (|x_old - xs|^2 / |x_new - xs|^2),
    phi the angle at xs between ns and the direction to the first vertex (Ouyang et al. 2021,
    Eq. 11). Component-first (3, ...) inputs, (...) output; 0 where either cosine is <= 0."""
    a, b = x_new - xs, x_old - xs
    da, db = (a * a).sum(axis=0), (b * b).sum(axis=0)
    ca = (a * ns).sum(axis=0) / np.sqrt(np.maximum(da, 1e-30))
    cb = (b * ns).sum(axis=0) / np.sqrt(np.maximum(db, 1e-30))
    ok = (ca > 0) & (cb > 0) & (da > 1e-12)
    return np.where(ok, ca * db / np.where(ok, cb * da, 1.0), 0.0)


def gi_target(pts: ShadingPoints, owner: Optional[np.ndarray], xs: np.ndarray, ns: np.ndarray,
              L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_hat (...), f (3, ...)): the target and the first-bounce integrand f_r cos L of
    samples (xs, ns, L: (3, ...)) at first vertices pts[owner] (owner: (...) int; None: the
    points themselves, point i at index i of the last axis, (3, ..., N) samples).

    f_r cos is the points' BSDF value towards xs: albedo / pi cos at Lambertian points, the
    points' ``bsdf`` at those marked ``specular``; zero where the owner is not valid or lies
    behind the sample's surface."""
    if owner is None:  # no gather: the points broadcast along the middle axes
        mid = (1,) * (xs.ndim - 2)
        at = lambda a: a.reshape(a.shape[:-1] + mid + a.shape[-1:])  # noqa: E731
        pc, nc, valid, albedo = at(pts.pc), at(pts.nc), at(pts.valid), at(pts.albedo.T)
    else:
        pc, nc = pts.pc.take(owner, axis=1), pts.nc.take(owner, axis=1)
        valid, albedo = pts.valid.take(owner), pts.albedo.T.take(owner, axis=1)
    d = xs - pc
    d2 = (d * d).sum(axis=0)
    cos_r = (d * nc).sum(axis=0)
    ok = valid & ((d * ns).sum(axis=0) < 0) & (d2 > 1e-12)  # x_r in front
    scale = np.maximum(cos_r, 0) * ok / (np.pi * np.sqrt(np.maximum(d2, 1e-30)))
    fcos = albedo * scale  # (3, ...) Lambertian f_r cos
    if pts.specular is not None:
        spec = at(pts.specular) if owner is None else pts.specular.take(owner)
        s = np.flatnonzero(spec & ok)
        if len(s):
            o = s % len(pts) if owner is None else owner.reshape(-1).take(s)
            ds = d.reshape(3, -1).take(s, axis=1).T
            sub = pts.take(o)
            val = sub.bsdf(sub, ds / np.sqrt(np.maximum((ds * ds).sum(1), 1e-30))[:, None])
            flat = fcos.reshape(3, -1)
            flat[:, s] = val.T
            fcos = flat.reshape(fcos.shape)
    f = fcos * L
    return luminance(np.moveaxis(f, 0, -1)), f


def _owner_points(pts: ShadingPoints, owner: np.ndarray) -> np.ndarray:
    """(3, ...) float64 first-vertex positions of pts[owner]."""
    return pts.p.T.take(owner, axis=1)


class ReSTIRGI(ReuseHistory):
    """ReSTIR GI over a sequence of frames (``GIConfig``): holds the reservoirs a frame leaves
    the next."""

    def initial(self, pts: ShadingPoints, s: Samples) -> Reservoirs:
        """One reservoir per point from its own sample (M = 1, W = 1 / pdf where p_hat > 0)."""
        n = len(pts)
        ph, _ = gi_target(pts, None, s.xs, s.ns, s.L)
        ph = ph * s.ok
        w = np.where(s.pdf > 0, ph / np.where(s.pdf > 0, s.pdf, 1.0), 0.0)
        r = Reservoirs({"xs": s.xs, "ns": s.ns, "L": s.L, "reusable": s.reusable & s.ok},
                       w.astype(np.float64), np.ones(n), ph.astype(np.float64), np.zeros(n))
        r.finalize()
        return r

    def _reuse(self, pts: ShadingPoints, r: Reservoirs, src: Reservoirs,
               src_pts: ShadingPoints, j: np.ndarray, mask: np.ndarray, visible, rng,
               cap: Optional[float] = None) -> tuple[Reservoirs, Optional[np.ndarray]]:
        """Resample each point's reservoir r with K inputs src[j] (j, mask: (K, N)) reconnected
        to it (weights with the Jacobian); returns (reservoirs, V(x_r, x_s) or None)."""
        n = len(pts)
        k = j.shape[0]
        # an input counts its M wherever the geometry matches, whatever its sample (a
        # zero-valued sample is a candidate too: dropping it would brighten); its sample
        # enters only if it can be reconnected
        m_in = src.M.take(j) if cap is None else np.minimum(src.M.take(j), cap)
        m_in = m_in * mask
        fields = {nm: np.concatenate([v[..., None, :], src.sample[nm].take(j, axis=-1)],
                                     axis=-2) for nm, v in r.sample.items()}  # (..., K+1, N)
        ph, _ = gi_target(pts, None, fields["xs"], fields["ns"], fields["L"])
        x_q = _owner_points(src_pts, j)
        # the inputs' samples are fields[...][..., 1:, :] (src's gathered once)
        jac = reconnection_jacobian(pts.p.T[:, None, :], x_q, fields["xs"][:, 1:],
                                    fields["ns"][:, 1:])
        usable = mask & fields["reusable"][1:]
        ms = np.concatenate([r.M[None], m_in])
        if self.config.unbiased and self.config.mis:
            return self._reuse_mis(pts, r, src, src_pts, j, mask, usable, fields, ph, jac, ms,
                                   x_q, visible, rng)
        if not self.config.unbiased:  # extreme Jacobians (grazing, close) make fireflies
            lim = self.config.max_jacobian
            usable = usable & (jac >= 1 / lim) & (jac <= lim)
        ws = np.concatenate([r.W[None], src.W.take(j) * jac * usable])
        out = Reservoirs.resample(fields, ph * ws * ms, ph, ms.sum(axis=0), rng.random(n))
        if not self.config.unbiased:
            out.finalize()
            return out, None
        # 1/Z (Bitterli et al. 2020, Alg. 6): Z sums the M of the inputs that could have
        # produced y: target > 0 and x_s visible at their owner (reusable y for other owners)
        xs, ns, L = out.sample["xs"], out.sample["ns"], out.sample["L"]
        has = out.p_hat > 0
        seen = has & _sees(visible, pts.p.T, pts.n.T, xs, has)
        ph_o, _ = gi_target(src_pts, j, np.broadcast_to(xs[:, None], (3, k, n)),
                            np.broadcast_to(ns[:, None], (3, k, n)),
                            np.broadcast_to(L[:, None], (3, k, n)))
        ok = mask & out.sample["reusable"] & has & (ph_o > 0)
        ok &= _sees(visible, x_q, src_pts.n.T.take(j, axis=1),
                    np.broadcast_to(xs[:, None], (3, k, n)), ok)
        out.finalize(seen * r.M + (ok * m_in).sum(axis=0))
        out.W = out.W * seen  # a sample x_r cannot see contributes 0 (and W = 0 onwards)
        return out, seen

    def _reuse_mis(self, pts, r, src, src_pts, j, mask, usable, fields, ph, jac, ms, x_q,
                   visible, rng):
        """The unbiased step with balance-heuristic weights (generalized RIS: Lin et al. 2022,
        "Generalized resampled importance sampling", Eq. 9 / 23; the MIS weights of Ouyang et
        al. 2021, Sec. 4.3).

        Input i (0: the point's own reservoir; 1..K: src[j]) has owner o_i, count M_i and
        sample y_i. With Q[a, i] = M_a p_hat_{o_a}(y_i) V(o_a, y_i) |J_{r->o_a}(y_i)| (0 where
        input a could not have produced y_i: another owner and a sample that is not
        reusable, or a geometric mismatch), m_i = Q[i, i] / sum_a Q[a, i] sums to 1 over the
        inputs that can produce each y, and input i enters with weight
        m_i p_hat_r(y_i) V(r, y_i) W_i |J_{o_i->r}(y_i)|; then W = w_sum / p_hat_r(y).
        Shadow rays: K (V(r, y_i), i >= 1) + K (K + 1) (V(o_a, y_i), a != i, a >= 1) per
        point, only where the product is not already 0.
        """
        k, n = j.shape
        xs, ns, L = fields["xs"], fields["ns"], fields["L"]  # (3, K+1, N)
        reusable = fields["reusable"]  # (K+1, N)
        # V(r, y_i): the point's own sample is seen (W is 0 otherwise); the others' are traced
        w_in = np.concatenate([r.W[None], src.W.take(j) * jac * usable])
        v_r = np.ones((k + 1, n), bool)
        v_r[1:] = _sees(visible, pts.p.T[:, None, :], pts.n.T[:, None, :], xs[:, 1:],
                        (ph[1:] > 0) & (w_in[1:] > 0))
        # rows a >= 1: the owners o_a of the other inputs, at every input's sample y_i
        ja = np.broadcast_to(j[:, None, :], (k, k + 1, n))
        xs_b = np.broadcast_to(xs[:, None], (3, k, k + 1, n))
        ph_a, _ = gi_target(src_pts, ja, xs_b, np.broadcast_to(ns[:, None], xs_b.shape),
                            np.broadcast_to(L[:, None], xs_b.shape))
        x_a = np.broadcast_to(x_q[:, :, None], xs_b.shape)
        j_ra = reconnection_jacobian(x_a, np.broadcast_to(pts.p.T[:, None, None, :], xs_b.shape),
                                     xs_b, np.broadcast_to(ns[:, None], xs_b.shape))
        may = (mask[:, None, :] & reusable[None]) & (ph_a > 0) & (j_ra > 0)  # (K, K+1, N)
        diag = np.eye(k, k + 1, 1, dtype=bool)[:, :, None]  # a == i: seen by construction
        target = ph * v_r
        # V(o_a, y_i) only where input i can enter (its weight m_i target_i w_i is 0 else,
        # whatever m_i is)
        rays = may & ~diag & ((w_in > 0) & (target > 0))[None]
        v_a = diag | _sees(visible, x_a, np.broadcast_to(
            src_pts.n.T.take(j, axis=1)[:, :, None], xs_b.shape), xs_b, rays)
        q = np.concatenate([(ms[0] * ph * v_r)[None],  # row a = 0: the point itself (J = 1)
                            ms[1:, None] * ph_a * j_ra * (may & v_a)])  # (K+1, K+1, N)
        qii = np.stack([q[i, i] for i in range(k + 1)])
        tot = q.sum(axis=0)
        m = np.where(tot > 0, qii / np.where(tot > 0, tot, 1.0), 0.0)
        out = Reservoirs.resample(fields, m * target * w_in, target, ms.sum(axis=0),
                                  rng.random(n))
        out.finalize(np.ones(n))  # W = w_sum / p_hat_r(y): the m_i normalise already
        return out, out.p_hat > 0

    def frame(self, pts: ShadingPoints, s: Samples, visible, rng,
              motion: Optional[np.ndarray] = None) -> np.ndarray:
        """The indirect light (3, S*H*W) of every point this frame; updates the state.

        Args:
          pts: S*H*W first vertices (chain-major); s: their initial samples.
          visible: visible(p, n, x, nx) -> bool (K,) shadow rays (``many_lights.visibility``).
          motion: (S*H*W, 2) offset in pixels to where each first vertex was in the previous
            frame (None: zero).
        """
        c = self.config
        h, w = self.shape
        n = len(pts)
        if n != self.chains * h * w:
            raise ValueError(f"ReSTIR GI got {n} points for {self.chains} chains of {h}x{w}")
        r = self.initial(pts, s)
        i = np.arange(n)
        pix = i % (h * w)
        base, x, y = i - pix, pix % w, pix // w
        seen = None
        if c.temporal and self.prev is not None:
            prev_r, prev_pts = self.prev
            mv = np.zeros((n, 2)) if motion is None else np.asarray(motion, np.float64)
            px = np.rint(x + mv[:, 0]).astype(np.int64)
            py = np.rint(y + mv[:, 1]).astype(np.int64)
            inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
            j = (base + np.clip(py, 0, h - 1) * w + np.clip(px, 0, w - 1))[None]
            mask = inside & self._similar(pts, prev_pts, j)
            r, seen = self._reuse(pts, r, prev_r, prev_pts, j, mask, visible, rng,
                                  cap=c.m_clamp)
        if c.spatial and c.k > 0:
            for _ in range(c.iterations):
                j, inside = spatial_neighbours(rng, x, y, base, (h, w), c.k, c.radius)
                mask = inside & self._similar(pts, pts, j)
                r, seen = self._reuse(pts, r, r, pts, j, mask, visible, rng)
        self.prev = (r, pts)
        _, f = gi_target(pts, None, r.sample["xs"], r.sample["ns"], r.sample["L"])
        return f * r.W  # (3, N); W is 0 where the unbiased form found x_s hidden


def _sees(visible, p: np.ndarray, n: np.ndarray, x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """V(p, x) where ``mask`` (...), False elsewhere: p, n, x component-first (3, ...)."""
    out = np.zeros(mask.shape, bool)
    i = np.flatnonzero(mask)
    if len(i):
        f = lambda a: np.broadcast_to(a, (3,) + mask.shape)[:, mask].T  # noqa: E731
        out.reshape(-1)[i] = np.asarray(visible(f(p), f(n), f(x), None), bool)
    return out


def new_restir_gi(width: int, height: int, spp: int, **config) -> ReSTIRGI:
    """A fresh ReSTIR GI state for (height, width) images with ``spp`` chains; ``config``:
    fields of ``GIConfig``, over the spatial reuse ``EQUAL_TIME`` gives its form (biased or
    unbiased, GIConfig's default)."""
    form = EQUAL_TIME[bool(config.get("unbiased", GIConfig.unbiased))]
    return ReSTIRGI(GIConfig(**{**form, **config}), (height, width), spp)
