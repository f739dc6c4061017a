"""The recurrent denoising autoencoder's network (Chaitanya et al. 2017, Sec. 4): a U-Net whose
encoder levels each carry a hidden state from frame to frame.

Per frame, with x the (N, H, W, N_IN) inputs (``features``) and h_l the hidden state of level l
from the previous frame (zeros on the first frame):

    encoder level l (Sec. 4.2, "recurrent connections"; Fig. 3):
        a_l   = relu(conv3x3(e_{l-1}))                       e_{-1} = x
        h_l'  = relu(conv3x3(relu(conv3x3([a_l, h_l]))))     the new hidden state
        e_l   = h_l', pooled 2x2 (max) as the next level's input
    decoder level l (deepest first; Sec. 4.1, skip connections):
        d_l   = relu(conv3x3(relu(conv3x3([upsample2(d_{l+1}), h_l']))))   d_L = h_L'
    output  = conv3x3(d_0): (N, H, W, 3), the log illumination log(1 + E); or, with
              ``RAEConfig.kernels`` = L > 0, (N, H, W, 25 L) logits of L dilated 5x5 kernels
              that ``model`` applies to the frame's noisy illumination (kernel prediction,
              Bako et al. 2017, in place of the paper's direct output); with
              ``RAEConfig.history``, one more channel: the weight of the history in the
              frame's temporal accumulation (``model.accumulate``)

With ``RAEConfig.history`` the inputs also hold the previous frame's accumulated illumination
warped by the motion vectors and its history length (``history_features``), and the kernels
filter this frame's accumulation instead of its noisy illumination: SVGF's temporal
integration (Schied et al. 2017, Sec. 4.1) with a learnt blend, fed back to the network as
Hasselgren et al. 2020 ("Neural Temporal Adaptive Sampling and Denoising") feed back the
warped previous frame, so that the network accumulates along the motion rather than only
within its receptive field.

The paper's network is deeper (5 pooled levels and a bottleneck) and wider; ``RAEConfig`` keeps
the same structure at a size that trains on a few CPU cores. The hidden state is not warped by
motion vectors (neither is the paper's): the recurrence learns to use the previous frame's
features as they are, within the receptive field of its convolutions.

Weights are a dict of arrays (``init``); every function here is pure.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["N_IN", "N_HISTORY", "KERNEL", "RAEConfig", "init", "cell", "zero_state", "features",
           "history_features"]

N_IN = 8  # log illumination (3), normal (3), depth as 1 / (1 + z) (1), roughness (1)
N_HISTORY = 4  # warped accumulation as log(1 + E) (3), 1 / (1 + history length) (1)
KERNEL = 5  # side of the predicted kernels


@dataclasses.dataclass(frozen=True)
class RAEConfig:
    """widths: channels of the encoder levels, full resolution first (each further level is
    pooled 2x2); the input is padded to a multiple of 2^(levels - 1) pixels. kernels: 0 for
    the direct output, L > 0 for L levels of predicted 5x5 kernels (level i dilated 2^i).
    history: accumulate the noisy illumination along the motion vectors before the kernels
    (module note). guided: the kernels are guided by normal, depth and luminance differences
    with predicted bandwidths, as KPCN's (``kpcn.apply``; needs kernels and history, whose
    geometry gives the guides). outlier_clamp: k of ``outliers.clamp_outliers`` applied to
    each frame's noisy illumination before the net and the accumulation see it (0: off).
    history_clamp: radius of the window whose same-surface maximum bounds the warped history
    (``model.clamp_history``; 0: off). guide_floor: the least bandwidth of every guide term
    (added to the predicted ones)."""

    widths: tuple = (12, 16, 24, 32)
    kernels: int = 0
    history: bool = False
    guided: bool = False
    outlier_clamp: float = 0.0
    history_clamp: int = 0
    guide_floor: float = 0.0

    def __post_init__(self):
        if self.guided and not (self.kernels and self.history):
            raise ValueError("RAEConfig.guided needs kernels > 0 and history")
        if self.history_clamp and not self.history:
            raise ValueError("RAEConfig.history_clamp needs history")
        if self.guide_floor and not self.guided:
            raise ValueError("RAEConfig.guide_floor needs guided kernels")

    @property
    def per_level(self) -> int:
        """Outputs per kernel level: the logits, then one bandwidth per guide if guided."""
        from jaxdenoise.kpcn.apply import GUIDES

        return KERNEL * KERNEL + (len(GUIDES) if self.guided else 0)

    @property
    def n_spatial(self) -> int:
        """Output channels of the frame's own estimate (direct or kernel logits)."""
        return self.per_level * self.kernels if self.kernels else 3

    @property
    def n_out(self) -> int:
        return self.n_spatial + int(self.history)

    @property
    def n_in(self) -> int:
        return N_IN + N_HISTORY * int(self.history)

    @property
    def levels(self) -> int:
        return len(self.widths)

    @property
    def multiple(self) -> int:
        return 2 ** (self.levels - 1)


def _conv_init(key, cin: int, cout: int):
    """He-normal 3x3 kernel (HWIO) and zero bias."""
    w = jax.random.normal(key, (3, 3, cin, cout)) * np.sqrt(2.0 / (9 * cin))
    return w.astype(jnp.float32), jnp.zeros(cout, jnp.float32)


def init(key, cfg: RAEConfig) -> dict:
    """Weights {"e{l}_{0,1,2}", "d{l}_{0,1}", "out"}: each a (w (3, 3, I, O), b (O,)) pair."""
    ws, keys, out = cfg.widths, iter(jax.random.split(key, 5 * cfg.levels + 1)), {}
    for lev, c in enumerate(ws):
        cin = cfg.n_in if lev == 0 else ws[lev - 1]
        out[f"e{lev}_0"] = _conv_init(next(keys), cin, c)
        out[f"e{lev}_1"] = _conv_init(next(keys), 2 * c, c)
        out[f"e{lev}_2"] = _conv_init(next(keys), c, c)
    for lev in range(cfg.levels - 1):
        out[f"d{lev}_0"] = _conv_init(next(keys), ws[lev + 1] + ws[lev], ws[lev])
        out[f"d{lev}_1"] = _conv_init(next(keys), ws[lev], ws[lev])
    out["out"] = _conv_init(next(keys), ws[0], cfg.n_out)
    if cfg.kernels or cfg.history:  # zero logits: box kernels, history as a running mean
        w, b = out["out"]
        keep = 0 if cfg.kernels else cfg.n_spatial
        out["out"] = (w.at[..., keep:].set(0.0), b)
    return out


def _conv(x, wb, act=True):
    w, b = wb
    y = jax.lax.conv_general_dilated(x, w, (1, 1), "SAME",
                                     dimension_numbers=("NHWC", "HWIO", "NHWC")) + b
    return jax.nn.relu(y) if act else y


def _pool(x):
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, 2, 2, 1), (1, 2, 2, 1), "VALID")


def _up(x):
    return jnp.repeat(jnp.repeat(x, 2, 1), 2, 2)


def zero_state(cfg: RAEConfig, n: int, h: int, w: int, dtype=jnp.float32) -> tuple:
    """Hidden states of a first frame: zeros (n, h / 2^l, w / 2^l, widths[l]) per level
    (h, w multiples of ``cfg.multiple``)."""
    return tuple(jnp.zeros((n, h >> lev, w >> lev, c), dtype)
                 for lev, c in enumerate(cfg.widths))


def cell(weights: dict, cfg: RAEConfig, state: tuple, x):
    """One frame: (state, x (N, H, W, cfg.n_in)) -> (new state, (N, H, W, cfg.n_out) output);
    the module note's equations. H, W: multiples of ``cfg.multiple``."""
    new, e = [], x
    for lev in range(cfg.levels):
        a = _conv(e, weights[f"e{lev}_0"])
        h = _conv(_conv(jnp.concatenate([a, state[lev]], -1), weights[f"e{lev}_1"]),
                  weights[f"e{lev}_2"])
        new.append(h)
        e = _pool(h)
    d = new[-1]
    for lev in range(cfg.levels - 2, -1, -1):
        d = _conv(_conv(jnp.concatenate([_up(d), new[lev]], -1), weights[f"d{lev}_0"]),
                  weights[f"d{lev}_1"])
    return tuple(new), _conv(d, weights["out"], act=False)


def features(color, albedo, normal, depth, roughness):
    """(..., H, W, N_IN) network inputs of one or more frames: log(1 + illumination) with the
    illumination = colour / albedo (``pipeline.demodulate``), the normal, 1 / (1 + depth) (0 at
    a miss's far depth) and the roughness."""
    from jaxdenoise.pipeline import demodulate

    illum = demodulate(color, albedo)[0]
    z = jnp.where(jnp.isfinite(depth), depth, 1e10)
    return jnp.concatenate([jnp.log1p(jnp.maximum(illum, 0.0)), normal,
                            1.0 / (1.0 + jnp.maximum(z, 0.0)), roughness], -1)


def history_features(warped, length):
    """(..., H, W, N_HISTORY) inputs of the warped accumulated illumination (..., H, W, 3) and
    its reprojected history length (..., H, W) (0 where disoccluded)."""
    return jnp.concatenate([jnp.log1p(jnp.maximum(warped, 0.0)),
                            (1.0 / (1.0 + length))[..., None]], -1)
