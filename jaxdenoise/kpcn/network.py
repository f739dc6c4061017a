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

``guided``: the net also predicts, per image, level and pixel, the bandwidths of the guide
term (``apply``: normal, depth, log luminance; a = softplus(raw)), 3 more outputs per level, so that kernels stop at edges the guides show without the net having to learn where.

Weights: ``{"w{i}": (3, 3, C_in, C_out) HWIO, "b{i}": (C_out,)}``, He-normal initialisation;
the last layer starts small, so training starts near uniform (box) kernels.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .apply import GUIDES, apply_kernels, bound_logits

__all__ = ["KPCNConfig", "filter_images", "forward", "init", "kernel_logits"]


@dataclasses.dataclass(frozen=True)
class KPCNConfig:
    """Static network configuration. n_in: input channels; width: hidden channels; dilations:
    of the 3 x 3 layers; k: kernel side; levels: a-trous levels of the kernel application;
    guided: predict guide bandwidths too (module note)."""
    n_in: int
    width: int = 32
    dilations: tuple[int, ...] = (1, 2, 4, 8, 1)
    k: int = 5
    levels: int = 3
    guided: bool = False

    @property
    def per_level(self) -> int:
        """Outputs per image and level: k^2 logits (+ one bandwidth per guide)."""
        return self.k * self.k + (len(GUIDES) if self.guided else 0)

    @property
    def n_out(self) -> int:
        return 2 * self.levels * self.per_level


def init(key: jax.Array, cfg: KPCNConfig) -> dict:
    """Fresh weights for ``cfg`` (float32 pytree)."""
    sizes = [cfg.n_in] + [cfg.width] * len(cfg.dilations)
    keys = jax.random.split(key, len(sizes))
    w = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        w[f"w{i}"] = jax.random.normal(keys[i], (3, 3, a, b), jnp.float32) * np.sqrt(2 / (9 * a))
        w[f"b{i}"] = jnp.zeros((b,), jnp.float32)
    n = len(cfg.dilations)
    w[f"w{n}"] = jax.random.normal(keys[n], (1, 1, cfg.width, cfg.n_out), jnp.float32) * 0.01
    b = jnp.zeros((2, cfg.levels, cfg.per_level), jnp.float32)
    w[f"b{n}"] = b.at[..., cfg.k * cfg.k:].set(1.0).reshape(-1)  # bandwidths start at ~1.3
    return w


def forward(weights: dict, x: jax.Array, cfg: KPCNConfig) -> jax.Array:
    """Raw outputs (B, H, W, n_out) of the net on normalised inputs (B, H, W, n_in)."""
    dims = ("NHWC", "HWIO", "NHWC")
    for i, d in enumerate(cfg.dilations):
        x = lax.conv_general_dilated(x, weights[f"w{i}"], (1, 1), "SAME", rhs_dilation=(d, d),
                                     dimension_numbers=dims) + weights[f"b{i}"]
        x = jax.nn.relu(x)
    n = len(cfg.dilations)
    return jnp.einsum("bhwc,co->bhwo", x, weights[f"w{n}"][0, 0]) + weights[f"b{n}"]


def kernel_logits(raw: jax.Array, cfg: KPCNConfig):
    """(H, W, n_out) raw outputs of one image -> (2, L, k^2, H, W) bounded kernel logits and
    (2, L, len(GUIDES), H, W) guide bandwidths (None unless ``cfg.guided``)."""
    h, w = raw.shape[:2]
    z = jnp.transpose(raw.reshape(h, w, 2, cfg.levels, cfg.per_level), (2, 3, 4, 0, 1))
    kk = cfg.k * cfg.k
    bw = jax.nn.softplus(z[:, :, kk:]) if cfg.guided else None
    return bound_logits(z[:, :, :kk]), bw


def filter_images(images: jax.Array, raw: jax.Array, cfg: KPCNConfig,
                  custom_grad: bool = True, guides=None) -> jax.Array:
    """Apply the predicted kernels of one image: images (P, H, W, 3) (demodulated direct and
    indirect, P = 2; or the direct light alone, P = 1, when a frame has no split and its
    indirect image is zero), raw (H, W, n_out), guides (``apply_kernels``; needed when
    ``cfg.guided``) -> (P, H, W, 3)."""
    z, bw = kernel_logits(raw, cfg)
    if cfg.guided and guides is None:
        raise ValueError("a guided KPCN needs the guides normal and depth")
    return jnp.stack([apply_kernels(images[i], z[i], cfg.k, custom_grad,
                                    None if bw is None else bw[i], guides)
                      for i in range(images.shape[0])])
