"""Applying predicted per-pixel kernels with the library's one filtering mechanism.

Bako et al. 2017 (KPCN), Eq. 5: out(p) = sum_q w_pq x_q with w_pq = exp(z_pq) / sum_q' exp(z_pq'),
a softmax of the network's logits z over the k x k neighbourhood of p. Here it runs through
``filters.core.weighted_sum``: its log-weight callable returns z_pq - z_pp (the mechanism anchors
the centre tap at log-weight 0 and normalises), and the logits enter as p-only feature planes,
so the forward pass and the memory-lean custom VJP (weights recomputed per tap, never stored) are
the library's own; no new hook was needed. Taps outside the image get weight 0 and the rest is
renormalised (the mechanism's border rule): the kernel is still a softmax over the taps inside.

Multi-scale variant (à-trous style): level i applies its k x k kernel dilated by 2^i to the
output of level i - 1, so L levels of 5 x 5 taps reach a (4 (2^L - 1) + 1)^2 footprint (29 x 29
for L = 3) with 25 L weights per pixel instead of 841. Every level is a convex combination, so
the whole filter is one too (non-negative weights summing to 1 at every pixel).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import lax

from jaxdenoise.filters.core import Plan, weighted_sum
from jaxdenoise.filters.named import dense_taps

__all__ = ["apply_kernels", "kernel_plan", "LOGIT_BOUND"]

LOGIT_BOUND = 10.0  # |logit| <= this (soft clamp): weight ratios stay below e^20, no overflow


@dataclasses.dataclass(frozen=True)
class _KernelLogW:
    """Log-weight of a tap: the logit of that tap minus the centre's (hashable: a Plan field)."""
    k: int
    dilation: int

    def __call__(self, tap, coefs, pf, fp, fq):
        r, z = self.k // 2, pf["logits"]
        i = (tap.dy // self.dilation + r) * self.k + (tap.dx // self.dilation + r)
        zi = z[i] if isinstance(i, int) else lax.dynamic_index_in_dim(z, i, 0, keepdims=False)
        return zi - z[(self.k * self.k) // 2]


def kernel_plan(k: int, dilation: int = 1, custom_grad: bool = True) -> Plan:
    """The weighted-sum plan of a k x k kernel (k odd) dilated by ``dilation``."""
    if k < 1 or k % 2 == 0:
        raise ValueError(f"kernel size must be odd and positive, got {k}")
    r = k // 2
    return Plan(dense_taps(r, dilation), _KernelLogW(k, dilation), (r * dilation, r * dilation),
                custom_grad)


def bound_logits(z):
    """Soft clamp of raw network outputs to (-LOGIT_BOUND, LOGIT_BOUND)."""
    return LOGIT_BOUND * jnp.tanh(z / LOGIT_BOUND)


def apply_kernels(image, logits, k: int, custom_grad: bool = True):
    """Filter ``image`` (H, W, C) with per-pixel kernels.

    Args:
      image: (H, W, C).
      logits: (L, k*k, H, W) kernel logits of L levels (row-major taps, dy then dx); level i
        is dilated by 2^i and applied to the output of level i - 1.
      k: kernel side (odd).

    Returns:
      (H, W, C) filtered image.
    """
    x = jnp.moveaxis(image, -1, 0)
    if logits.ndim != 4 or logits.shape[1] != k * k or logits.shape[2:] != x.shape[1:]:
        raise ValueError(f"logits must be (L, {k * k}, {x.shape[1]}, {x.shape[2]}), "
                         f"got {logits.shape}")
    out = image
    for level in range(logits.shape[0]):
        out, _ = weighted_sum(kernel_plan(k, 2 ** level, custom_grad), x, None, {},
                              {"logits": logits[level]}, {})
        x = jnp.moveaxis(out, -1, 0)
    return out
