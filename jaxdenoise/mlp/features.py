"""Per-pixel features of Kalantari et al. 2015 ("A Machine Learning Approach for Filtering Monte
Carlo Noise", SIGGRAPH 2015, Sec. 4.1: primary features and their secondary statistics).

The paper computes its statistics from the samples of each pixel; a Frame carries only pixel
means and the luminance variance of the colour mean, so the statistics here are taken over
pixel means in a neighbourhood:

- ``{buf}.mean1``: the pixel's value (1x1 block mean);
- ``{buf}.mean7``, ``{buf}.std7``: mean and standard deviation over the 7x7 block;
- ``{buf}.meandev3``: mean absolute deviation from the 3x3 block mean;
- ``{buf}.mediandev3``: median absolute deviation from the 3x3 block median;
- ``{buf}.grad``: gradient magnitude (central differences);

for ``buf`` in colour, normal, albedo, depth; plus ``variance`` (the 1x1 standard deviation of
the colour mean: the per-sample std of other buffers needs the samples, which frames lack) and
``spp`` (the sample count, a frame-level number the caller passes). Multi-channel buffers give
one number per statistic: the statistic of each channel, averaged over channels.

HDR colour, depth and the standard deviation are compressed with ``log1p`` first, so that
features stay finite and comparable for radiance up to 1e6 and miss depths far away.
"""

from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp

from jaxdenoise.frame import Frame, FrameError

__all__ = ["BUFFERS", "STATS", "ALL_FEATURES", "STAT_WINDOW", "available_features",
           "compute_features", "features_reach", "feature_stats", "normalise"]

BUFFERS = ("color", "normal", "albedo", "depth")
STATS = ("mean1", "mean7", "std7", "meandev3", "mediandev3", "grad")
ALL_FEATURES = tuple(f"{b}.{s}" for b in BUFFERS for s in STATS) + ("variance", "spp")
# The side of the window each statistic reads around the pixel (the gradient's central
# differences read the 3x3 neighbourhood; "variance" and "spp" read the pixel alone).
STAT_WINDOW = {"mean1": 1, "mean7": 7, "std7": 7, "meandev3": 3, "mediandev3": 3, "grad": 3}

# Buffers whose range is unbounded (HDR radiance, far misses) are log-compressed.
_LOG_BUFFERS = {"color", "depth"}
_EPS = 1e-12


def _field_of(name: str) -> str:
    return name.split(".")[0]


def available_features(frame: Frame, spp: Optional[float] = None) -> tuple[str, ...]:
    """The features of ``ALL_FEATURES`` that ``frame`` (and ``spp`` when given) allow, in order."""
    have = set(frame.present())
    return tuple(n for n in ALL_FEATURES
                 if (n == "spp" and spp is not None) or (n != "spp" and _field_of(n) in have))


def _floating(a) -> jax.Array:
    """``a`` as a JAX array of at least float32 precision (float64 stays float64)."""
    a = jnp.asarray(a)
    return a.astype(jnp.result_type(a.dtype, jnp.float32))


def _window_stack(x: jax.Array, k: int) -> jax.Array:
    """(k*k, H, W, C) shifted copies of (H, W, C) ``x``, edge-padded: the k x k neighbourhoods."""
    r = k // 2
    h, w = x.shape[:2]
    xp = jnp.pad(x, ((r, r), (r, r), (0, 0)), mode="edge")
    return jnp.stack([xp[i:i + h, j:j + w] for i in range(k) for j in range(k)])


def _box_mean(x: jax.Array, k: int) -> jax.Array:
    """Mean of (H, W, C) ``x`` over k x k blocks centred on each pixel (edge-padded)."""
    r = k // 2
    xp = jnp.pad(x, ((r, r), (r, r), (0, 0)), mode="edge")
    s = jax.lax.reduce_window(xp, 0.0, jax.lax.add, (k, k, 1), (1, 1, 1), "VALID")
    return s / (k * k)


def _gradient_magnitude(x: jax.Array) -> jax.Array:
    """|grad x| of (H, W, C) ``x`` by central differences (one-sided at the border)."""
    xp = jnp.pad(x, ((1, 1), (1, 1), (0, 0)), mode="edge")
    gy = 0.5 * (xp[2:, 1:-1] - xp[:-2, 1:-1])
    gx = 0.5 * (xp[1:-1, 2:] - xp[1:-1, :-2])
    return jnp.sqrt(gx * gx + gy * gy + _EPS)


def _buffer_stats(x: jax.Array, stats: Sequence[str]) -> dict[str, jax.Array]:
    """The requested statistics (each (H, W)) of one (H, W, C) buffer, channel-averaged."""
    out = {}
    if "mean1" in stats:
        out["mean1"] = x.mean(-1)
    if "mean7" in stats or "std7" in stats:
        k = STAT_WINDOW["mean7"]
        m = _box_mean(x, k)
        out["mean7"] = m.mean(-1)
        var = jnp.maximum(_box_mean(x * x, k) - m * m, 0.0)
        out["std7"] = jnp.sqrt(var + _EPS).mean(-1)
    if "meandev3" in stats or "mediandev3" in stats:
        win = _window_stack(x, STAT_WINDOW["meandev3"])
        out["meandev3"] = jnp.abs(win - win.mean(0)).mean(0).mean(-1)
        out["mediandev3"] = jnp.median(jnp.abs(win - jnp.median(win, axis=0)), axis=0).mean(-1)
    if "grad" in stats:
        out["grad"] = _gradient_magnitude(x).mean(-1)
    return {s: out[s] for s in stats}


def features_reach(names: Sequence[str]) -> int:
    """How far (pixels, max(|dy|, |dx|)) from a pixel the features ``names`` read."""
    return max([STAT_WINDOW[n.split(".")[1]] // 2 for n in names if "." in n] + [0])


def compute_features(frame: Frame, names: Sequence[str], spp: Optional[float] = None
                     ) -> jax.Array:
    """(H, W, F) raw (unnormalised) features ``names`` of ``frame``, in that order.

    ``names`` is a static tuple drawn from ``ALL_FEATURES``. Raises FrameError naming the buffer
    when the frame lacks one a feature needs, or when ``"spp"`` is asked for and ``spp`` is None.
    Differentiable with respect to the frame's buffers.
    """
    unknown = [n for n in names if n not in ALL_FEATURES]
    if unknown:
        raise ValueError(f"unknown feature(s) {unknown}; known: {', '.join(ALL_FEATURES)}")
    needed = [f for f in BUFFERS + ("variance",) if any(_field_of(n) == f for n in names)]
    frame.require(*needed)
    if "spp" in names and spp is None:
        raise FrameError("the model uses the sample-count feature 'spp' but no spp was given")
    h, w = frame.shape
    columns = {}
    for buf in BUFFERS:
        stats = [n.split(".")[1] for n in names if _field_of(n) == buf]
        if not stats:
            continue
        x = _floating(getattr(frame, buf))
        if buf in _LOG_BUFFERS:
            x = jnp.log1p(jnp.maximum(x, 0.0))
        for s, v in _buffer_stats(x, stats).items():
            columns[f"{buf}.{s}"] = v
    if "variance" in names:
        var = jnp.maximum(_floating(frame.variance)[..., 0], 0.0)
        columns["variance"] = jnp.log1p(jnp.sqrt(var + _EPS))
    if "spp" in names:
        columns["spp"] = jnp.broadcast_to(jnp.log2(jnp.asarray(spp, jnp.float32)), (h, w))
    return jnp.stack([columns[n] for n in names], axis=-1)


def feature_stats(features: Sequence[jax.Array], min_std: float = 1e-3
                  ) -> tuple[jax.Array, jax.Array]:
    """Per-feature mean and standard deviation, each (F,), over all pixels of the (H, W, F)
    feature images ``features`` (the normalisation stored with a model). The std is floored at
    ``min_std`` so that a feature constant in training (one spp, say) does not blow up."""
    flat = jnp.concatenate([jnp.reshape(f, (-1, f.shape[-1])) for f in features])
    return flat.mean(0), jnp.maximum(flat.std(0), min_std)


def normalise(features: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """(features - mean) / std, broadcasting the (F,) statistics over (..., F) features."""
    return (features - mean) / std
