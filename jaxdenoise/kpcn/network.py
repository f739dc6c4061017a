"""The kernel-predicting network: a small fully convolutional net (plain pytree of weights).

Architecture (``KPCNConfig``): ``len(dilations)`` 3 x 3 convolutions of ``width`` channels with
ReLU, dilated by ``dilations`` (1, 2, 4, 8, 1: a 33 x 33 receptive field from five layers,
the context aggregation of Yu and Koltun 2016), then a 1 x 1 convolution to the kernel logits:
2 images (direct, indirect) x L levels x k^2 taps. Bako et al. 2017 use 9 layers of 100
channels and one 21 x 21 kernel; that trains for days on a GPU, this for an hour on 2 cores.

k = 5 with L = 3 levels (dilations 1, 2, 4): 75 weights per pixel and image reach a 29 x 29
footprint, wider than the paper's 21 x 21, at 1/6 of its per-tap cost; k = 3 would need five
levels (with gaps the net cannot fill) for the same reach, and k = 7 doubles the cost of every
level for a footprint the 5 x 5 stack already covers.

``unet`` (widths c_0 .. c_S, e.g. (16, 32, 64)): a U-Net-shaped predictor instead (Ronneberger
et al. 2015; the shape of Open Image Denoise's and of Vogels et al. 2018's kernel predictors):
one 3 x 3 layer of c_0 channels at full resolution, then per scale s >= 1 a 2 x 2 average pool
and two 3 x 3 layers of c_s channels; back up, per scale a bilinear 2x upsampling, concatenation
with the encoder's features of that scale (skip) and one 3 x 3 layer (none at full resolution:
the 1 x 1 output layer reads the upsampled features and the full-resolution ones). Most of the
work runs at 1/4 and 1/16 of the pixels and the receptive field grows with every scale, which
the grain of low-spp flat walls needs; inputs are edge-padded to a multiple of 2^S
(``KPCNConfig.align``) and the outputs cropped back.

``guided``: the net also predicts, per image, level and pixel, the bandwidths of the guide
term (``apply``: normal, depth, log luminance; a = softplus(raw)), 3 more outputs per level,
so that kernels stop at edges the guides show without the net having to learn where.

``blend``: the net also predicts, per image and pixel, a weight beta in (0, 1) (a sigmoid), and
the same kernels also filter the light as rendered (not divided by albedo); the result is
beta albedo K(light / albedo) + (1 - beta) K(light). Demodulation removes texture from what is
filtered where the albedo buffer explains the colour's detail; where it does not (a renderer
whose albedo of a conductor is its specular reflectance; pixels that an edge or a thin rod
covers in part, whose albedo is an average of unlike surfaces) dividing and multiplying back
paints the albedo's pattern onto the result, and filtering the light as rendered is better.

Weights: ``{"w{i}": (3, 3, C_in, C_out) HWIO, "b{i}": (C_out,)}``, He-normal initialisation;
the last layer starts small, so training starts near uniform (box) kernels.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .apply import GUIDES, apply_kernels, bound_logits

__all__ = ["BLEND_INIT", "KPCNConfig", "blend_weights", "filter_images", "forward", "init",
           "features", "kernel_logits", "output", "output_layer"]

BLEND_INIT = 3.0  # the initial raw blend output: beta = sigmoid(3) = 0.95, mostly demodulated


@dataclasses.dataclass(frozen=True)
class KPCNConfig:
    """Static network configuration. n_in: input channels; width: hidden channels; dilations:
    of the 3 x 3 layers; k: kernel side; levels: a-trous levels of the kernel application;
    guided: predict guide bandwidths too; blend: predict the demodulated / as-rendered blend
    weight (module note); outlier_clamp: k of ``outliers.clamp_outliers``
    applied to the light before the net sees it (``model.KPCN``; 0: off); mirror: average the
    output with that of the left-right mirrored frame (``model.KPCN``); sure_radius,
    sure_ridge: the blend weights refitted to the noisy light per pixel over a (2 r + 1)^2
    window (``model.sure_blend_shift``; radius 0: off; needs ``blend``)."""
    n_in: int
    width: int = 32
    dilations: tuple[int, ...] = (1, 2, 4, 8, 1)
    k: int = 5
    levels: int = 3
    guided: bool = False
    unet: tuple[int, ...] = ()
    blend: bool = False
    outlier_clamp: float = 0.0
    mirror: bool = False
    sure_radius: int = 0
    sure_ridge: float = 0.0

    @property
    def per_level(self) -> int:
        """Outputs per image and level: k^2 logits (+ one bandwidth per guide)."""
        return self.k * self.k + (len(GUIDES) if self.guided else 0)

    @property
    def align(self) -> int:
        """The multiple of pixels the net's pooling grid repeats by (1: none)."""
        return 2 ** (len(self.unet) - 1) if self.unet else 1

    @property
    def per_part(self) -> int:
        """Outputs per image: every level's, then the blend weight's raw value (if ``blend``)."""
        return self.levels * self.per_level + (1 if self.blend else 0)

    @property
    def n_out(self) -> int:
        return 2 * self.per_part


def _conv_shapes(cfg: KPCNConfig) -> list[tuple[int, int]]:
    """(C_in, C_out) of every 3 x 3 layer, in the order ``forward`` runs them."""
    if not cfg.unet:
        sizes = [cfg.n_in] + [cfg.width] * len(cfg.dilations)
        return list(zip(sizes[:-1], sizes[1:]))
    c = cfg.unet
    enc = [(cfg.n_in, c[0])]
    for s in range(1, len(c)):
        enc += [(c[s - 1], c[s]), (c[s], c[s])]
    dec = [(c[s + 1] + c[s], c[s]) for s in range(len(c) - 2, 0, -1)]
    return enc + dec


def output_layer(cfg: KPCNConfig) -> int:
    """The index i of the 1 x 1 output layer's weights ``w{i}``, ``b{i}``."""
    return len(_conv_shapes(cfg))


def receptive_radius(cfg: KPCNConfig) -> int:
    """How far from a pixel the net's output there reads its input: a 3 x 3 layer dilated by
    d adds d; in the U-Net a layer at scale s adds 2^s, the pool into scale s 2^(s-1), the
    upsampling out of it 2^s (its bilinear neighbour), plus the edge padding's alignment."""
    if not cfg.unet:
        return sum(cfg.dilations)
    n = len(cfg.unet)
    enc = 1 + sum(2 ** (s - 1) + 2 * 2 ** s for s in range(1, n))
    dec = sum(2 ** s for s in range(1, n)) + sum(2 ** s for s in range(1, n - 1))
    return enc + dec + cfg.align


def _out_width(cfg: KPCNConfig) -> int:
    return cfg.unet[1] + cfg.unet[0] if cfg.unet else cfg.width


def init(key: jax.Array, cfg: KPCNConfig) -> dict:
    """Fresh weights for ``cfg`` (float32 pytree)."""
    if cfg.unet and len(cfg.unet) < 2:
        raise ValueError(f"a U-Net needs at least two scales, got widths {cfg.unet}")
    shapes = _conv_shapes(cfg)
    keys = jax.random.split(key, len(shapes) + 1)
    w = {}
    for i, (a, b) in enumerate(shapes):
        w[f"w{i}"] = jax.random.normal(keys[i], (3, 3, a, b), jnp.float32) * np.sqrt(2 / (9 * a))
        w[f"b{i}"] = jnp.zeros((b,), jnp.float32)
    n = len(shapes)
    w[f"w{n}"] = jax.random.normal(keys[n], (1, 1, _out_width(cfg), cfg.n_out), jnp.float32) * 0.01
    b = jnp.zeros((2, cfg.levels, cfg.per_level), jnp.float32)
    b = b.at[..., cfg.k * cfg.k:].set(1.0).reshape(2, -1)  # bandwidths start at ~1.3
    if cfg.blend:
        b = jnp.concatenate([b, jnp.full((2, 1), BLEND_INIT, jnp.float32)], 1)
    w[f"b{n}"] = b.reshape(-1)
    return w


def _conv(x, w, b, dilation: int = 1):
    y = lax.conv_general_dilated(x, w, (1, 1), "SAME", rhs_dilation=(dilation, dilation),
                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jax.nn.relu(y + b)


def _pool2(x):
    """2 x 2 average pool of (B, H, W, C), H and W even."""
    b, h, w, c = x.shape
    return x.reshape(b, h // 2, 2, w // 2, 2, c).mean(axis=(2, 4))


def _up2(x):
    """Bilinear 2x upsampling of (B, H, W, C), pixel centres kept (edge-clamped): an output
    pixel is 3/4 its parent plus 1/4 the parent's neighbour on its side."""
    def axis(x, ax):
        n = x.shape[ax]
        prev = jnp.concatenate([lax.slice_in_dim(x, 0, 1, axis=ax),
                                lax.slice_in_dim(x, 0, n - 1, axis=ax)], axis=ax)
        nxt = jnp.concatenate([lax.slice_in_dim(x, 1, n, axis=ax),
                               lax.slice_in_dim(x, n - 1, n, axis=ax)], axis=ax)
        lo, hi = 0.75 * x + 0.25 * prev, 0.75 * x + 0.25 * nxt
        out = jnp.stack([lo, hi], axis=ax + 1)
        return out.reshape(x.shape[:ax] + (2 * n,) + x.shape[ax + 1:])
    return axis(axis(x, 1), 2)


def _unet(weights: dict, x: jax.Array, cfg: KPCNConfig) -> jax.Array:
    """The U-Net's features (B, H, W, c_1 + c_0) before the output layer (module note)."""
    h, w = x.shape[1:3]
    a = cfg.align
    x = jnp.pad(x, ((0, 0), (0, -h % a), (0, -w % a), (0, 0)), mode="edge")
    i = itertools.count()  # the layers in _conv_shapes' order
    layer = lambda x: _conv(x, weights[f"w{(j := next(i))}"], weights[f"b{j}"])
    skips = [layer(x)]
    for _ in cfg.unet[1:]:
        skips.append(layer(layer(_pool2(skips[-1]))))
    y = skips.pop()
    while len(skips) > 1:
        y = layer(jnp.concatenate([_up2(y), skips.pop()], axis=-1))
    y = jnp.concatenate([_up2(y), skips.pop()], axis=-1)
    return y[:, :h, :w]


def features(weights: dict, x: jax.Array, cfg: KPCNConfig) -> jax.Array:
    """The features (B, H, W, C) the 1 x 1 output layer reads, of normalised inputs (B, H, W,
    n_in): the U-Net's (``_unet``) or the dilated stack's last layer."""
    if cfg.unet:
        return _unet(weights, x, cfg)
    for i, d in enumerate(cfg.dilations):
        x = _conv(x, weights[f"w{i}"], weights[f"b{i}"], d)
    return x


def output(weights: dict, x: jax.Array, cfg: KPCNConfig, parts: int = 2, order=None,
           mirrored=None) -> jax.Array:
    """The 1 x 1 output layer: raw outputs (B, parts n_out / 2, H, W) of features x (B, H,
    W, C).

    ``mirrored`` (B, H, W, C), with ``order`` (the permutation of ``model.mirror_raw``): the
    mean of the outputs of x and of features of the mirrored frame already flipped back, the
    latter's outputs permuted by ``order``. By linearity this is one product with the two
    feature sets stacked and the permuted weights beside the plain ones, so the ~170 output
    planes are written once instead of twice and then averaged.

    The outputs come as planes, the layout the kernels read: the layer is one matrix product
    of (outputs, channels) with the features as planes (channels, H W). Made channels last
    and transposed afterwards, these planes cost XLA:CPU a strided transpose that took
    longer than the product itself."""
    n, m = len(_conv_shapes(cfg)), parts * cfg.n_out // 2
    w, bias = weights[f"w{n}"][0, 0, :, :m].T, weights[f"b{n}"][:m]
    if mirrored is not None:
        x = jnp.concatenate([x, mirrored], -1)
        w = 0.5 * jnp.concatenate([w, w[order]], 1)
        bias = 0.5 * (bias + bias[order])
    b, h, wd, c = x.shape
    planes = jnp.transpose(x, (0, 3, 1, 2)).reshape(b, c, h * wd)
    raw = jnp.matmul(w, planes) + bias[:, None]
    return raw.reshape(b, m, h, wd)


def forward(weights: dict, x: jax.Array, cfg: KPCNConfig, parts: int = 2) -> jax.Array:
    """Raw outputs (B, parts n_out / 2, H, W) of the net on normalised inputs (B, H, W, n_in):
    those of the direct and the indirect image (``parts`` 2), or of the direct image alone
    (1: a frame without the split, whose indirect image is zero)."""
    return output(weights, features(weights, x, cfg), cfg, parts)


def kernel_logits(raw: jax.Array, cfg: KPCNConfig):
    """(P n_out / 2, H, W) raw outputs of one image -> (P, L, k^2, H, W) bounded kernel logits
    and (P, L, len(GUIDES), H, W) guide bandwidths (None unless ``cfg.guided``)."""
    h, w = raw.shape[1:]
    z = raw.reshape(-1, cfg.per_part, h, w)[:, :cfg.levels * cfg.per_level]
    z = z.reshape(-1, cfg.levels, cfg.per_level, h, w)
    kk = cfg.k * cfg.k
    bw = jax.nn.softplus(z[:, :, kk:]) if cfg.guided else None
    return bound_logits(z[:, :, :kk]), bw


def blend_weights(raw: jax.Array, cfg: KPCNConfig) -> jax.Array:
    """(P n_out / 2, H, W) raw outputs of one image -> (P, H, W, 1) blend weights beta of the
    demodulated result (module note; ``cfg.blend``)."""
    h, w = raw.shape[1:]
    return jax.nn.sigmoid(raw.reshape(-1, cfg.per_part, h, w)[:, -1, :, :, None])


def filter_images(images: jax.Array, raw: jax.Array, cfg: KPCNConfig,
                  custom_grad: bool = True, guides=None) -> jax.Array:
    """Apply the predicted kernels of one image: images (P, H, W, C) (demodulated direct and
    indirect, P = 2; or the direct light alone, P = 1, when a frame has no split and its
    indirect image is zero; C = 3, or 6 with the light as rendered after the demodulated
    light, which alone gives the luminance guide), raw (P n_out / 2, H, W), guides
    (``apply_kernels``; needed when ``cfg.guided``) -> (P, H, W, C)."""
    z, bw = kernel_logits(raw, cfg)
    if cfg.guided and guides is None:
        raise ValueError("a guided KPCN needs the guides normal and depth")
    return jnp.stack([apply_kernels(images[i], z[i], cfg.k, custom_grad,
                                    None if bw is None else bw[i], guides)
                      for i in range(images.shape[0])])
