"""KPCN as a denoiser: weights, input normalisation and configuration, called on a Frame
(``jaxdenoise/models/kpcn.jdn`` ships with the package; saved and loaded like every denoiser)."""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxdenoise.denoiser import Denoised, Denoiser
from jaxdenoise.frame import Frame
from jaxdenoise.metrics import RELMSE_EPS
from jaxdenoise.outliers import clamp_outliers, window_sum
from jaxdenoise.pipeline import remodulate
from jaxdenoise.xla import sum_slices

from . import inputs, network
from .network import KPCNConfig

__all__ = ["FEATURE_REACH", "KPCN", "apply_predicted", "denoise_parts", "mirror_order",
           "mirror_raw", "new_model", "predict", "sure_blend_shift", "with_blend", "with_guides"]

# How far the network inputs of a pixel read (``inputs.features``: differences to the right
# and lower neighbours).
FEATURE_REACH = 1
# The window radius of the outlier clamp (``KPCNConfig.outlier_clamp``): 7 x 7 pixels, wider
# than a highlight, narrower than the kernels' reach.
OUTLIER_RADIUS = 3


class KPCN(Denoiser):
    """weights (network pytree), norm_mean / norm_std ((F,) input normalisation), config."""

    needs = ("albedo", "normal", "depth", "variance")
    description = ("kernel-predicting CNN (Bako et al. 2017), 3 levels of 5x5 per-pixel kernels "
                   "(guided by normal, depth and luminance) on demodulated direct and indirect "
                   "light")
    weights: dict
    norm_mean: jax.Array
    norm_std: jax.Array
    config: KPCNConfig = eqx.field(static=True)

    @property
    def reach(self) -> int:
        """The inputs' reach, plus the net's receptive radius (``network.receptive_radius``),
        plus the kernels' (level i: (k // 2) 2^i): a level reads the previous level's output,
        filtered with the logits predicted at the tap, plus the outlier clamp's window."""
        cfg = self.config
        net = network.receptive_radius(cfg)
        kernels = sum((cfg.k // 2) * 2 ** i for i in range(cfg.levels))
        return self.conditioning_reach + FEATURE_REACH + net + kernels + cfg.sure_radius

    @property
    def align(self) -> int:
        return self.config.align

    def parameters(self) -> dict:
        return {}

    def replace(self, **kw) -> KPCN:
        return dataclasses.replace(self, **kw)

    def __call__(self, frame: Frame) -> Denoised:
        """The denoised colour of ``frame`` (needs albedo, normal, depth and a variance: the
        front door estimates one where the file has none, ``api.complete``).

        With ``config.mirror``, a self-ensemble over the frame and its left-right mirror image
        (as the geometric self-ensemble of Lim et al. 2017, "Enhanced Deep Residual Networks
        for Single Image Super-Resolution", averages a network over flips and rotations): the
        inputs' differences to the right neighbour make the net's output depend on the
        orientation, and the ensemble cancels what of its error does. The raw outputs of the
        net on both orientations are averaged (the mirrored one flipped back, its taps
        mirrored: ``mirror_raw``) before one application of the kernels, whose cost is then
        paid once. Only the horizontal mirror: light comes from above in most scenes, which a
        vertical flip would turn over."""
        self.check(frame)
        frame = self.conditioned(frame)
        images, variances = inputs.split_images(frame)
        feats = inputs.features(frame, images, variances)
        if not inputs.has_split(frame):
            images = images[:1]  # the indirect image is zero: filtering it gives zero
        parts = images.shape[0]
        if self.config.mirror:
            back = network.features(self.weights, _normalised(self, inputs.features(
                _mirrored(frame, self.align))[None]), self.config)
            raw = network.output(self.weights, network.features(
                self.weights, _normalised(self, feats[None]), self.config), self.config, parts,
                mirror_order(self.config, parts), jnp.flip(back, 2)[:, :, :frame.shape[1]])
        else:
            raw = predict(self, feats[None], parts)
        out = apply_predicted(self, raw, images[None], jnp.asarray(frame.albedo)[None],
                              inputs.guides(frame)[None])
        return Denoised(out[0])

    @property
    def conditioning_reach(self) -> int:
        """The outlier clamp's window radius where it is on."""
        return OUTLIER_RADIUS if self.config.outlier_clamp > 0 else 0

    def conditioned(self, frame: Frame) -> Frame:
        """``frame`` with its light (colour, and direct and indirect where it has the split)
        and their variances clamped by ``outliers.clamp_outliers`` where
        ``config.outlier_clamp`` is set (training sees the frames as rendered)."""
        k = self.config.outlier_clamp
        if k <= 0:
            return frame

        def clamp(x, v):
            if x is None:
                return None, v
            return clamp_outliers(jnp.asarray(x), k, OUTLIER_RADIUS,
                                  None if v is None else jnp.asarray(v))

        (c, v), (d, dv), (i, iv) = (clamp(frame.color, frame.variance),
                                    clamp(frame.direct, frame.direct_variance),
                                    clamp(frame.indirect, frame.indirect_variance))
        return frame._replace(color=c, variance=v, direct=d, direct_variance=dv, indirect=i,
                              indirect_variance=iv)


def _mirrored(frame: Frame, align: int) -> Frame:
    """``frame`` padded on the right to a multiple of ``align`` columns (edge replication) and
    mirrored left-right; motion's x component negated. Padding first puts the mirrored net's
    pooling grid where it is in the mirrored whole frame for every tile that starts at a
    multiple of ``align`` (``tiles.plan``), so tiles still join seamlessly."""
    pad = (-frame.shape[1]) % align

    def flip(name, a):
        if a is None or np.ndim(a) != 3:
            return a
        a = jnp.flip(jnp.pad(jnp.asarray(a), ((0, 0), (0, pad), (0, 0)), mode="edge"), 1)
        return a * jnp.asarray([-1.0, 1.0], a.dtype) if name == "motion" else a

    return frame._replace(**{k: flip(k, getattr(frame, k)) for k in frame._fields})


def new_model(key, config: KPCNConfig, norm_mean=None, norm_std=None) -> KPCN:
    n = config.n_in
    mean = jnp.zeros(n) if norm_mean is None else jnp.asarray(norm_mean, jnp.float32)
    std = jnp.ones(n) if norm_std is None else jnp.asarray(norm_std, jnp.float32)
    return KPCN(network.init(key, config), mean, std, config)


def with_guides(model: KPCN) -> KPCN:
    """The guided version of an unguided ``model`` (to warm-start training): the same net
    and logits, bandwidth outputs with zero weights and their initial bias."""
    cfg = model.config
    if cfg.guided:
        return model
    new = dataclasses.replace(cfg, guided=True)
    fresh = network.init(jax.random.PRNGKey(0), new)
    n, kk = len(cfg.dilations), cfg.k * cfg.k
    shape = (2, cfg.levels)
    w_old = model.weights[f"w{n}"].reshape(cfg.width, *shape, kk)
    b_old = model.weights[f"b{n}"].reshape(*shape, kk)
    w_new = fresh[f"w{n}"].reshape(cfg.width, *shape, new.per_level)
    b_new = fresh[f"b{n}"].reshape(*shape, new.per_level)
    w_new = w_new.at[..., :kk].set(w_old).at[..., kk:].set(0.0)
    weights = dict(model.weights, **{f"w{n}": w_new.reshape(1, 1, cfg.width, new.n_out),
                                     f"b{n}": b_new.at[..., :kk].set(b_old).reshape(-1)})
    return model.replace(weights=weights, config=new)


def with_blend(model: KPCN) -> KPCN:
    """``model`` with the demodulated / as-rendered blend (``network`` module note), to
    warm-start training: the same net, kernels and bandwidths, and a blend output of zero
    weights and bias ``network.BLEND_INIT`` (mostly the demodulated result, as before)."""
    cfg = model.config
    if cfg.blend:
        return model
    new = dataclasses.replace(cfg, blend=True)
    n = network.output_layer(cfg)
    w, b = model.weights[f"w{n}"], model.weights[f"b{n}"]
    c = w.shape[2]
    w = jnp.concatenate([w.reshape(c, 2, -1), jnp.zeros((c, 2, 1), w.dtype)], -1)
    b = jnp.concatenate([b.reshape(2, -1), jnp.full((2, 1), network.BLEND_INIT, b.dtype)], -1)
    weights = dict(model.weights, **{f"w{n}": w.reshape(1, 1, c, new.n_out),
                                     f"b{n}": b.reshape(-1)})
    return model.replace(weights=weights, config=new)


def _normalised(model: KPCN, feats):
    return (feats - model.norm_mean) / model.norm_std


def predict(model: KPCN, feats, parts: int):
    """The net's raw outputs (B, parts n_out / 2, H, W) on raw inputs (B, H, W, F)
    (``network.forward``; ``parts`` 1 for a frame without the split)."""
    return network.forward(model.weights, _normalised(model, feats), model.config, parts)


def mirror_order(cfg: KPCNConfig, parts: int) -> np.ndarray:
    """The permutation of raw outputs (``mirror_raw``) that makes a mirrored frame's outputs
    those of the frame: each level's k x k logits (row-major taps, dy then dx) with dx
    negated, since the mirrored frame's tap (dy, dx) is the frame's (dy, -dx). Bandwidths
    and blend weights belong to the pixel and keep their place."""
    k = cfg.k
    taps = np.arange(k * k).reshape(k, k)[:, ::-1].ravel()
    level = np.concatenate([taps, np.arange(k * k, cfg.per_level)])
    part = np.concatenate([level + i * cfg.per_level for i in range(cfg.levels)]
                          + [np.arange(cfg.levels * cfg.per_level, cfg.per_part)])
    return np.concatenate([part + i * cfg.per_part for i in range(parts)])


def mirror_raw(raw, cfg: KPCNConfig):
    """Raw outputs (B, M, H, W) of a mirrored frame as outputs of the frame itself: flipped
    left-right and permuted by ``mirror_order``."""
    return jnp.flip(raw[:, mirror_order(cfg, raw.shape[1] // cfg.per_part)], -1)


def apply_predicted(model: KPCN, raw, images, albedo, guides, custom_grad: bool = True):
    """The kernels of raw outputs (B, P n_out / 2, H, W) applied: images (B, P, H, W, 3)
    demodulated direct / indirect (``network.filter_images``), albedo (B, H, W, 3), guides (B,
    H, W, N_GUIDES) -> (B, H, W, 3) remodulated colour, direct + indirect (each part blended
    with its light as rendered by the predicted weights where ``config.blend``)."""
    cfg = model.config
    remod = jax.vmap(jax.vmap(remodulate, (0, None)))
    if cfg.blend:
        images = jnp.concatenate([images, remod(images, albedo)], -1)

    def one(im, r, g):
        return network.filter_images(im, r, cfg, custom_grad, inputs.guide_dict(g))

    filt = jax.vmap(one)(images, raw, guides)                       # (B, P, H, W, C)
    out = remod(filt[..., :3], albedo)
    if not cfg.blend:
        return sum_slices(out, 1)
    beta = jax.vmap(lambda r: network.blend_weights(r, cfg))(raw)
    delta = out - filt[..., 3:]
    blended = sum_slices(filt[..., 3:] + beta * delta, 1)
    if cfg.sure_radius <= 0:
        return blended
    # One shift for all parts, bounded so that every part's weight stays in [0, 1]: the
    # result is then one line through the blend, which two passes over the parts give.
    delta = sum_slices(delta, 1)
    shift = jax.vmap(sure_blend_shift, (0, 0, 0, None, None))(
        delta, sum_slices(images[..., 3:], 1), blended, cfg.sure_radius, cfg.sure_ridge)
    parts = [beta[:, i] for i in range(beta.shape[1])]
    shift = jnp.clip(shift, -functools.reduce(jnp.minimum, parts),
                     1.0 - functools.reduce(jnp.maximum, parts))
    return blended + shift * delta


def sure_blend_shift(delta, noisy, blended, radius: int, ridge: float):
    """The shift of the blend weights (H, W, 1) that fits, per pixel and by least squares
    over its (2 r + 1)^2 window, the blended result (H, W, 3) ``blended`` + s ``delta`` to the
    noisy light ``noisy`` (H, W, 3), where ``delta`` is the demodulated result minus the one
    as rendered (summed over the parts), in relMSE's weights 1 / (blended^2 + 0.01):

        s = sum_N w delta . (noisy - blended) / (sum_N w |delta|^2 + ridge sum_N w |noisy -
        blended|^2).

    Stein's unbiased risk estimate (Stein 1981) of either result is its squared distance to
    the noisy light minus the noise variance plus twice the noise's share in it; both apply the
    same kernels to the same samples, so the last two terms cancel in their difference (where
    albedo varies slowly) and the fit ranks the blends by their error, as Rousselle et al.
    2013 ("Robust Denoising using Feature and Color Information") weigh candidate filters by
    SURE estimates over a window. The ridge shrinks the shift toward the net's weights where
    the noise (the residual's energy) outweighs the evidence: at 1 spp, and where both
    results agree."""
    w = lax.stop_gradient(1.0 / ((sum_slices(blended, -1) / 3) ** 2 + RELMSE_EPS))
    res = noisy - blended
    num = window_sum(w * sum_slices(delta * res, -1), radius, "edge")
    den = (window_sum(w * sum_slices(delta * delta, -1), radius, "edge")
           + ridge * window_sum(w * sum_slices(res * res, -1), radius, "edge"))
    return jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 0.0)[..., None]


def denoise_parts(model: KPCN, feats, images, albedo, guides, custom_grad: bool = True):
    """Batched core of one orientation: feats (B, H, W, F) raw inputs, images (B, P, H, W, 3),
    albedo (B, H, W, 3), guides (B, H, W, N_GUIDES) -> (B, H, W, 3) (``predict``, then
    ``apply_predicted``)."""
    raw = predict(model, feats, images.shape[1])
    return apply_predicted(model, raw, images, albedo, guides, custom_grad)
