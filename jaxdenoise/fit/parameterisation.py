"""Parameterisations: from an unconstrained vector ``z`` to the positive parameters of a filter.

From few to many parameters (``KINDS``):

- ``global``: one value per parameter (a per-level parameter is shared by all levels);
- ``per_level``: one value per à-trous level for the parameters whose default is per level,
  shape (L,), one value for the others;
- ``tiles``: a coarse (ty, tx) grid per parameter, bilinearly interpolated (in log space) to an
  (H, W) map (an (L, H, W) map, equal over levels, for per-level parameters);
- ``pixel``: an (H, W) map per parameter, with the smoothness penalty
  ``smoothness * sum_params (mean(dy log p)^2 + mean(dx log p)^2)`` (finite differences between
  4-neighbours; in log space, so it is scale free).

Every parameter lives in a stated range [lo, hi] (``DEFAULT_BOUNDS`` unless the caller says
otherwise) through the bounded log transform ``log p = log lo + (log hi - log lo) sigmoid(z)``:
any z, however large, gives a finite p inside the bounds, so no start can produce a NaN. Starts
are mapped into the open range: a start at (or beyond) a bound begins a fraction ``EDGE`` of the
log range inside it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

KINDS = ("global", "per_level", "tiles", "pixel")
DEFAULT_BOUNDS = (1e-4, 1e4)
EDGE = 1e-3


@dataclasses.dataclass(frozen=True)
class Parameterisation:
    """Static description of a parameterisation (hashable, so jitted code is reused).

    Attributes:
      kind: one of KINDS.
      names: the free parameters, in order.
      levels: per name, L when the parameter is per level (default of shape (L,)), else 0.
      blocks: per name, the shape of its block of z.
      bounds: per name, (lo, hi) with 0 < lo < hi.
      image_shape: (H, W) of the frames (used by tiles and pixel).
      smoothness: weight of the pixel kind's penalty.
    """

    kind: str
    names: tuple[str, ...]
    levels: tuple[int, ...]
    blocks: tuple[tuple[int, ...], ...]
    bounds: tuple[tuple[float, float], ...]
    image_shape: tuple[int, int]
    smoothness: float = 0.0

    @property
    def size(self) -> int:
        """Number of free scalars."""
        return int(sum(math.prod(b) for b in self.blocks))

    def _split(self, z):
        out, i = [], 0
        for b in self.blocks:
            n = math.prod(b)
            out.append(z[i:i + n].reshape(b))
            i += n
        return out

    def log_blocks(self, z):
        """log p for each free parameter, in its block shape."""
        return [_bounded_log(zb, lo, hi) for zb, (lo, hi) in zip(self._split(z), self.bounds)]

    def params(self, z) -> dict:
        """z (size,) -> dict name -> positive array in the shape the filter takes."""
        h, w = self.image_shape
        out = {}
        for name, lev, lp in zip(self.names, self.levels, self.log_blocks(z)):
            if self.kind in ("tiles", "pixel"):
                if lp.shape != (h, w):
                    lp = jax.image.resize(lp, (h, w), method="linear")
                if lev:
                    lp = jnp.broadcast_to(lp, (lev, h, w))
            out[name] = jnp.exp(lp)
        return out

    def penalty(self, z):
        """Residual vector of the smoothness penalty (empty unless kind == 'pixel')."""
        if self.kind != "pixel" or self.smoothness == 0:
            return jnp.zeros((0,), z.dtype)
        parts = []
        for lp in self.log_blocks(z):
            for d in (jnp.diff(lp, axis=0), jnp.diff(lp, axis=1)):
                if d.size:
                    parts.append(d.ravel() * math.sqrt(self.smoothness / d.size))
        return jnp.concatenate(parts) if parts else jnp.zeros((0,), z.dtype)

    def init(self, params0: dict) -> jax.Array:
        """The z that reproduces ``params0`` (clipped into the bounds), fitted to the blocks."""
        parts = []
        for name, lev, block, (lo, hi) in zip(self.names, self.levels, self.blocks, self.bounds):
            p = np.asarray(params0[name], np.float64)
            if not np.all(np.isfinite(p)) or np.any(p <= 0):
                raise ValueError(f"start value of {name!r} must be positive and finite, got {p}")
            lp = _reduce(np.log(p), block, lev, self.kind)
            t = np.clip((lp - math.log(lo)) / (math.log(hi) - math.log(lo)), EDGE, 1 - EDGE)
            parts.append(np.log(t / (1 - t)).ravel())
        return jnp.asarray(np.concatenate(parts) if parts else np.zeros(0), jnp.float32)


def _bounded_log(z, lo, hi):
    a, b = math.log(lo), math.log(hi)
    return a + (b - a) * jax.nn.sigmoid(z)


def _reduce(lp: np.ndarray, block: tuple, lev: int, kind: str) -> np.ndarray:
    """Fit a start log-value of any accepted shape (scalar, (L,), (H, W), (L, H, W)) to a block."""
    if block == ():
        return np.asarray(lp.mean())
    if kind == "per_level":  # block (L,)
        return lp.reshape(lp.shape[0], -1).mean(1) if lp.ndim and lp.shape[0] == lev \
            else np.full(block, lp.mean())
    if lev and lp.ndim in (1, 3) and lp.shape[0] == lev:  # per level -> one map for all levels
        lp = lp.mean(0)
    if lp.ndim != 2:
        return np.full(block, lp.mean())
    return np.asarray(jax.image.resize(lp, block, method="linear", antialias=True))


def make(kind: str, params0: dict, image_shape: tuple[int, int], *, free=None, bounds=None,
         tiles: tuple[int, int] = (4, 4), smoothness: float = 1e-2) -> Parameterisation:
    """Build a Parameterisation of ``params0``'s parameters (or only those named in ``free``).

    ``bounds``: (lo, hi) for every parameter, or a dict name -> (lo, hi) (others get
    DEFAULT_BOUNDS). ``tiles``: the (ty, tx) grid of the tiles kind (clipped to the image).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown parameterisation {kind!r}; known: {', '.join(KINDS)}")
    names = tuple(sorted(params0 if free is None else free))
    unknown = [n for n in names if n not in params0]
    if unknown:
        raise ValueError(f"no start value for parameter(s) {unknown}; have {sorted(params0)}")
    h, w = image_shape
    levels, blocks, bnds = [], [], []
    for n in names:
        shape = np.shape(params0[n])
        lev = shape[0] if len(shape) in (1, 3) else 0
        levels.append(lev)
        blocks.append({"global": (), "per_level": (lev,) if lev else (),
                       "tiles": (min(tiles[0], h), min(tiles[1], w)), "pixel": (h, w)}[kind])
        b = bounds.get(n, DEFAULT_BOUNDS) if isinstance(bounds, dict) else (bounds or DEFAULT_BOUNDS)
        lo, hi = float(b[0]), float(b[1])
        if not 0 < lo < hi < math.inf:
            raise ValueError(f"bounds of {n!r} must satisfy 0 < lo < hi < inf, got {b}")
        bnds.append((lo, hi))
    return Parameterisation(kind, names, tuple(levels), tuple(blocks), tuple(bnds),
                            (int(h), int(w)), float(smoothness if kind == "pixel" else 0.0))
