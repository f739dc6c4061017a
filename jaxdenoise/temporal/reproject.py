"""Reprojection of per-pixel history through motion vectors, with geometric consistency tests.

The scheme is the one of SVGF (Schied et al. 2017, Sec. 4.1, and its reference implementation):
each pixel fetches the previous frame's buffers at ``p + motion`` with the four bilinear taps;
a tap counts only where the previous frame saw the same surface there (depth within a tolerance
scaled by the depth's screen-space gradient, normals close, same object id). When no bilinear
tap survives, a 3x3 neighbourhood around the rounded position is tried with uniform weights; when
that fails too, the pixel is disoccluded and its history length is 0.

The history length of a reprojected pixel is the tap-weighted mean of the surviving taps'
lengths (``history="weighted"``). The maximum over taps (``history="max"``) is kept for
comparison: it hands a freshly disoccluded pixel the long history of an old neighbour, which
lowers its blend weight and its variance estimate and so prolongs noise and ghosting there.

Coordinates: pixel (i, j) is row i, column j; ``motion[..., 0]`` is the column (x) offset and
``motion[..., 1]`` the row (y) offset, in pixels, from this pixel to where its first hit was in
the previous frame (DESIGN.md), so the previous position of pixel (i, j) is
(i + motion_y, j + motion_x) in the same index units.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from ..filters import depth_gradient

__all__ = ["Geometry", "ReprojectConfig", "Reprojected", "reproject", "depth_fwidth",
           "geometry_of", "resample_catmull_rom"]


class Geometry(NamedTuple):
    """The buffers that identify a surface at a pixel; any may be ``None`` (test skipped).

    depth: (H, W, 1) camera-space z; normal: (H, W, 3) unit (zero marks a miss);
    objectid: (H, W, 1) integer object index.
    """

    depth: Optional[jax.Array] = None
    normal: Optional[jax.Array] = None
    objectid: Optional[jax.Array] = None


def geometry_of(frame) -> Geometry:
    """The Geometry of a ``jaxdenoise.frame.Frame`` (its depth, normal and objectid)."""
    return Geometry(frame.depth, frame.normal, frame.objectid)


@dataclasses.dataclass(frozen=True)
class ReprojectConfig:
    """Static settings of the consistency tests (hashable: pass as a static jit argument).

    depth_sigma: a tap is consistent when |z_prev - z| <= depth_sigma * (fwidth(z) +
      depth_rel * z), fwidth the one-sided screen-space depth gradient of this pixel.
    normal_cos: minimal dot product of the current and previous normals. Loose (60 degrees)
      because low-spp normals are averages over the pixel's samples: at silhouettes and
      creases they swing from frame to frame although the surface is the same (0.9 rejected
      8% of the pixels of the `thin` scene's sequence, 0.5 rejects 3.5%).
    fallback: try the 3x3 neighbourhood when no bilinear tap is consistent.
    history: "weighted" (tap-weighted mean of history lengths) or "max" (maximum over taps).
    min_weight: bilinear taps whose consistent weights sum below this count as failed.
    """

    depth_sigma: float = 4.0
    depth_rel: float = 0.01
    normal_cos: float = 0.5
    fallback: bool = True
    history: str = "weighted"
    min_weight: float = 0.01

    def __post_init__(self):
        if self.history not in ("weighted", "max"):
            raise ValueError(f"history must be 'weighted' or 'max', got {self.history!r}")


class Reprojected(NamedTuple):
    """Result of ``reproject``.

    values: the history pytree resampled at the previous positions (zeros where invalid);
    history_len: (H, W) reprojected history length (0 where disoccluded);
    valid: (H, W) bool, reprojection succeeded (bilinear or fallback) and history_len > 0.
    """

    values: object
    history_len: jax.Array
    valid: jax.Array


def depth_fwidth(depth: jax.Array) -> jax.Array:
    """(H, W, 1) -> (H, W): |dz/dx| + |dz/dy| from the filters' silhouette-robust gradient
    (the smaller one-sided difference, so that an edge pixel keeps its own surface's slope)."""
    return jnp.sum(jnp.abs(depth_gradient(jnp.moveaxis(depth, -1, 0))), axis=0)


def _consistent(cur: Geometry, prev: Geometry, fwidth, iy, ix, cfg: ReprojectConfig):
    """(T, H, W) bool: taps (iy, ix) of the previous frame show the current pixel's surface."""
    ok = jnp.ones(iy.shape, bool)
    if cur.depth is not None and prev.depth is not None:
        z = cur.depth[..., 0]
        zp = prev.depth[..., 0][iy, ix]
        tol = cfg.depth_sigma * (fwidth + cfg.depth_rel * jnp.abs(z))
        ok &= jnp.abs(zp - z) <= tol
    if cur.normal is not None and prev.normal is not None:
        n = cur.normal
        n_prev = prev.normal[iy, ix]
        dot = jnp.sum(n * n_prev, axis=-1)
        # zero normals mark misses: two misses agree, a miss and a hit do not
        miss = jnp.sum(n * n, axis=-1) < 0.25
        miss_prev = jnp.sum(n_prev * n_prev, axis=-1) < 0.25
        ok &= jnp.where(miss | miss_prev, miss == miss_prev, dot >= cfg.normal_cos)
    if cur.objectid is not None and prev.objectid is not None:
        ok &= prev.objectid[..., 0][iy, ix] == cur.objectid[..., 0]
    return ok


def _combine(history, history_len, iy, ix, w, cfg):
    """Normalised weighted sum of taps (T, H, W) of every history buffer and of the lengths."""
    wsum = jnp.sum(w, axis=0)
    safe = jnp.where(wsum > 0, wsum, 1.0)
    wn = w / safe

    def fetch(buf):
        return jnp.einsum("thw,thwc->hwc", wn, buf[iy, ix])

    values = jax.tree_util.tree_map(fetch, history)
    h_taps = history_len[iy, ix]
    if cfg.history == "weighted":
        h = jnp.sum(wn * h_taps, axis=0)
    else:
        h = jnp.max(jnp.where(w > 0, h_taps, 0.0), axis=0)
    return values, h, wsum


def reproject(history, history_len: jax.Array, prev: Geometry, cur: Geometry,
              motion: jax.Array, cfg: ReprojectConfig = ReprojectConfig()) -> Reprojected:
    """Fetch the previous frame's ``history`` at this frame's previous positions.

    Args:
      history: pytree of (H, W, C) buffers of the previous frame.
      history_len: (H, W) history length of the previous frame (0 = nothing there yet).
      prev, cur: Geometry of the previous and the current frame (same fields present).
      motion: (H, W, 2) offsets (x, y) in pixels from each pixel to its previous position.
      cfg: static settings.

    Returns:
      Reprojected(values, history_len, valid), see its docstring. Differentiable with
      respect to the history values (the tap weights depend only on motion and geometry).
    """
    h, w = motion.shape[:2]
    rows = jnp.arange(h, dtype=motion.dtype)[:, None]
    cols = jnp.arange(w, dtype=motion.dtype)[None, :]
    y = rows + motion[..., 1]
    x = cols + motion[..., 0]
    history_len = history_len.astype(motion.dtype)
    fw = depth_fwidth(cur.depth) if cur.depth is not None else None

    def taps(dy, dx, base_y, base_x):
        ty = base_y[None] + dy[:, None, None]
        tx = base_x[None] + dx[:, None, None]
        inside = (ty >= 0) & (ty < h) & (tx >= 0) & (tx < w)
        ty = jnp.clip(ty, 0, h - 1)
        tx = jnp.clip(tx, 0, w - 1)
        ok = inside & _consistent(cur, prev, fw, ty, tx, cfg)
        ok &= history_len[ty, tx] > 0
        return ty, tx, ok

    # bilinear 2x2
    y0 = jnp.floor(y)
    x0 = jnp.floor(x)
    fy, fx = y - y0, x - x0
    y0, x0 = y0.astype(jnp.int32), x0.astype(jnp.int32)
    dy = jnp.array([0, 0, 1, 1])
    dx = jnp.array([0, 1, 0, 1])
    wy = jnp.stack([1 - fy, 1 - fy, fy, fy])
    wx = jnp.stack([1 - fx, fx, 1 - fx, fx])
    ty, tx, ok = taps(dy, dx, y0, x0)
    wb = jnp.where(ok, wy * wx, 0.0)
    values, h_rep, wsum = _combine(history, history_len, ty, tx, wb, cfg)
    bilinear_ok = wsum >= cfg.min_weight
    valid = bilinear_ok

    if cfg.fallback:
        yr = jnp.floor(y + 0.5).astype(jnp.int32)
        xr = jnp.floor(x + 0.5).astype(jnp.int32)
        d = jnp.arange(-1, 2)
        dy3 = jnp.repeat(d, 3)
        dx3 = jnp.tile(d, 3)
        ty3, tx3, ok3 = taps(dy3, dx3, yr, xr)
        w3 = ok3.astype(motion.dtype)
        values3, h3, wsum3 = _combine(history, history_len, ty3, tx3, w3, cfg)
        use3 = ~bilinear_ok & (wsum3 > 0)
        pick = lambda a, b: jnp.where(use3[..., None], b, a)
        values = jax.tree_util.tree_map(pick, values, values3)
        h_rep = jnp.where(use3, h3, h_rep)
        valid = bilinear_ok | use3

    values = jax.tree_util.tree_map(lambda v: jnp.where(valid[..., None], v, 0.0), values)
    h_rep = jnp.where(valid, h_rep, 0.0)
    return Reprojected(values, h_rep, valid)


def _catmull_rom_weights(t):
    """(..,) fractional positions -> (4, ..) weights of the taps at -1, 0, 1, 2 (sum 1)."""
    t2, t3 = t * t, t * t * t
    return jnp.stack([0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
                      0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2)])


def resample_catmull_rom(buf: jax.Array, motion: jax.Array, fallback: jax.Array,
                         prev: Geometry, cur: Geometry,
                         cfg: ReprojectConfig = ReprojectConfig()) -> jax.Array:
    """Catmull-Rom (4x4) resampling of ``buf`` (H, W, C) at each pixel's previous position.

    The sharper history fetch of TAA (Karis 2014): bilinear fetches blur the history a little
    at every frame of sub-pixel motion, and the blur accumulates. Used only where all 16 taps
    are inside the image and pass the consistency tests of ``reproject`` (its wider footprint
    would otherwise pull the other side of a silhouette in); elsewhere the pixel keeps
    ``fallback`` (H, W, C), its bilinear fetch. Negative lobes can overshoot, which the
    neighbourhood clipping that follows bounds.
    """
    h, w = motion.shape[:2]
    y = jnp.arange(h, dtype=motion.dtype)[:, None] + motion[..., 1]
    x = jnp.arange(w, dtype=motion.dtype)[None, :] + motion[..., 0]
    y0, x0 = jnp.floor(y), jnp.floor(x)
    wy, wx = _catmull_rom_weights(y - y0), _catmull_rom_weights(x - x0)
    y0, x0 = y0.astype(jnp.int32), x0.astype(jnp.int32)
    d = jnp.arange(-1, 3)
    iy = y0[None] + jnp.repeat(d, 4)[:, None, None]  # (16, H, W)
    ix = x0[None] + jnp.tile(d, 4)[:, None, None]
    inside = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
    iy, ix = jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)
    fw = depth_fwidth(cur.depth) if cur.depth is not None else None
    ok = jnp.all(inside & _consistent(cur, prev, fw, iy, ix, cfg), axis=0)
    wts = (wy[:, None] * wx[None, :]).reshape(16, h, w)
    out = jnp.einsum("thw,thwc->hwc", wts, buf[iy, ix])
    return jnp.where(ok[..., None], out, fallback)
