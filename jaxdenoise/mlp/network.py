"""The per-pixel network of Kalantari et al. 2015 (Sec. 4.2): a small multilayer perceptron from
the normalised features of a pixel to the positive parameters of a filter at that pixel.

The weights are a plain pytree, a dict ``{"w0", "b0", "w1", "b1", ...}`` of arrays; the layer
sizes follow from their shapes. Hidden layers use the sigmoid of the paper; the outputs pass
through a softplus (the paper's "softplus outputs", Eq. 6) scaled so that a zero output gives
the filter's default parameter: ``p = default * softplus(z + log(e - 1))``. With the last layer
initialised to zero, training starts from the default filter.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["init", "forward", "n_layers", "output_size", "to_params"]

_SHIFT = float(np.log(np.e - 1.0))  # softplus(_SHIFT) == 1
_P_MIN, _P_MAX = 1e-6, 1e6  # the predicted parameters' range


def init(key: jax.Array, n_in: int, n_out: int, hidden: Sequence[int] = (10,)) -> dict:
    """Weights of an MLP n_in -> hidden... -> n_out: Glorot-normal hidden layers, zero output.

    Returns ``{"w{i}": (fan_in, fan_out), "b{i}": (fan_out,)}`` float32 arrays.
    """
    sizes = [n_in, *hidden, n_out]
    keys = jax.random.split(key, len(sizes) - 1)
    weights = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        last = i == len(sizes) - 2
        scale = 0.0 if last else np.sqrt(2.0 / (a + b))
        weights[f"w{i}"] = scale * jax.random.normal(keys[i], (a, b), jnp.float32)
        weights[f"b{i}"] = jnp.zeros((b,), jnp.float32)
    return weights


def n_layers(weights: dict) -> int:
    """Number of affine layers in ``weights``."""
    return sum(1 for k in weights if k.startswith("w"))


def output_size(weights: dict) -> int:
    return int(weights[f"w{n_layers(weights) - 1}"].shape[1])


def forward(weights: dict, x: jax.Array) -> jax.Array:
    """Raw outputs (..., n_out) of the MLP on normalised features (..., n_in).

    Sigmoid hidden units, linear last layer (``to_params`` applies the softplus).
    """
    n = n_layers(weights)
    for i in range(n):
        x = x @ weights[f"w{i}"] + weights[f"b{i}"]
        if i < n - 1:
            x = jax.nn.sigmoid(x)
    return x


def to_params(z: jax.Array, names: Sequence[str], defaults: dict) -> dict:
    """Map raw outputs (H, W, n_out) to the filter's named positive parameter maps.

    A parameter whose default is a scalar takes one output and becomes an (H, W) map; one whose
    default has shape (L,) (per à-trous level) takes L outputs and becomes (L, H, W). Outputs are
    consumed in ``names`` order. ``p = default * softplus(z + log(e - 1))``, clamped to
    [1e-6, 1e6], the range in which the filters and their gradients are tested finite: a large
    negative z makes the softplus 0 in float32 (at z < -104), and a filter at sigma 0 has NaN
    gradients (an L-BFGS step of a test's training run went there).
    """
    out, i = {}, 0
    for name in names:
        d = jnp.asarray(defaults[name], z.dtype)
        if d.ndim == 0:
            p = d * jax.nn.softplus(z[..., i] + _SHIFT)
            i += 1
        else:
            k = d.shape[0]
            zz = jnp.moveaxis(z[..., i:i + k], -1, -3)  # (L, H, W)
            p = d[:, None, None] * jax.nn.softplus(zz + _SHIFT)
            i += k
        out[name] = jnp.clip(p, _P_MIN, _P_MAX)
    if i != z.shape[-1]:
        raise ValueError(f"network has {z.shape[-1]} outputs but parameters {list(names)} "
                         f"need {i}")
    return out
