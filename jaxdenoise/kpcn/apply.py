"""Applying predicted per-pixel kernels with the library's one filtering mechanism.

Bako et al. 2017 (KPCN), Eq. 5: out(p) = sum_q w_pq x_q with w_pq = exp(z_pq) / sum_q' exp(z_pq'),
a softmax of the network's logits z over the k x k neighbourhood of p. Here it runs through
``filters.core.weighted_sum`` with the factor "tap_logits" (``filters.factors``): its log-weight
is z_pq - z_pp (the mechanism anchors the centre tap at log-weight 0 and normalises), the
logits a (k*k, H, W) p-only plane, so the forward pass, the memory-lean custom VJP (weights
recomputed per tap, never stored) and the CPU kernels are the library's own. Taps outside the
image get weight 0 and the rest is renormalised (the mechanism's border rule): the kernel is
still a softmax over the taps inside.

Multi-scale variant (à-trous style): level i applies its k x k kernel dilated by 2^i to the
output of level i - 1, so L levels of 5 x 5 taps reach a (4 (2^L - 1) + 1)^2 footprint (29 x 29
for L = 3) with 25 L weights per pixel instead of 841. Every level is a convex combination, so
the whole filter is one too (non-negative weights summing to 1 at every pixel).

Guided kernels (``guides`` given): the logits gain a cross-bilateral term,
z_pq - sum_g a_g(p) s_g |f_g(q) - f_g(p)|^2, with per-pixel bandwidths a_g >= 0 that the net
predicts next to the logits, for the guides normal, relative depth and the log luminance of
the level's input (re-read after every level, as in a-trous/SVGF; Bako et al. 2017 feed such
features to the net only). No albedo guide: the demodulated light does not change at albedo
edges, and each guide costs about one image channel per tap, forward and reverse. A small net cannot learn from scratch
where each of its 25 taps crosses a silhouette; with the guide term it only learns how much
to trust each guide, and the softmax stays a softmax (still Eq. 5, normalised and >= 0). Each
guide term is the colour factor's squared-distance Gaussian on that guide ("color@normal",
...), its coefficient the plane s_g a_g.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxdenoise.color import LUMA
from jaxdenoise.filters.core import Plan, weighted_sum
from jaxdenoise.filters.factors import LogWeight
from jaxdenoise.filters.named import dense_taps

__all__ = ["GUIDES", "GUIDE_SCALES", "GUIDE_TERMS", "LOGIT_BOUND", "apply_kernels",
           "kernel_plan"]

LOGIT_BOUND = 10.0  # |logit| <= this (soft clamp): weight ratios stay below e^20, no overflow
GUIDES = ("normal", "depth", "lum")
# s_g: a squared difference of one "typical edge" (normals 90 degrees apart: 2; depth 10%;
# log luminance 1) times s_g is about 1-2, so bandwidths a_g start at one scale.
GUIDE_SCALES = (1.0, 100.0, 1.0)
# The guide terms of the log-weight: the colour factor's squared distance on each guide.
GUIDE_TERMS = tuple(f"color@{g}" for g in GUIDES)


def kernel_plan(k: int, dilation: int = 1, custom_grad: bool = True,
                guided: bool = False) -> Plan:
    """The weighted-sum plan of a k x k kernel (k odd) dilated by ``dilation``."""
    if k < 1 or k % 2 == 0:
        raise ValueError(f"kernel size must be odd and positive, got {k}")
    r = k // 2
    logw = LogWeight(("tap_logits",) + (GUIDE_TERMS if guided else ()))
    # Rows of taps in a scan on the XLA path: unrolled (the filters' default for small stencils
    # on large images) compiled in twice the time and ran no faster.
    return Plan(dense_taps(r, dilation), logw, (r * dilation, r * dilation), custom_grad,
                scan=True)


def bound_logits(z):
    """Soft clamp of raw network outputs to (-LOGIT_BOUND, LOGIT_BOUND)."""
    return LOGIT_BOUND * jnp.tanh(z / LOGIT_BOUND)


def _log_luminance(x):
    """(1, H, W) log(1 + luminance) of non-negative planes (3, H, W)."""
    return jnp.log1p(sum(LUMA[i] * jnp.maximum(x[i], 0.0) for i in range(3)))[None]


def apply_kernels(image, logits, k: int, custom_grad: bool = True, bandwidths=None,
                  guides=None):
    """Filter ``image`` (H, W, C) with per-pixel kernels.

    Args:
      image: (H, W, C).
      logits: (L, k*k, H, W) kernel logits of L levels (row-major taps, dy then dx); level i
        is dilated by 2^i and applied to the output of level i - 1.
      k: kernel side (odd).
      bandwidths: None, or (L, len(GUIDES), H, W) non-negative guide bandwidths a_g.
      guides: with ``bandwidths``, a dict of (H, W, C_g) planes "normal" and "depth";
        "lum" is computed from the first three channels of each level's input.

    Returns:
      (H, W, C) filtered image.
    """
    x = jnp.moveaxis(image, -1, 0)
    if logits.ndim != 4 or logits.shape[1] != k * k or logits.shape[2:] != x.shape[1:]:
        raise ValueError(f"logits must be (L, {k * k}, {x.shape[1]}, {x.shape[2]}), "
                         f"got {logits.shape}")
    guided = bandwidths is not None
    if guided:
        qf = {g: jnp.moveaxis(guides[g], -1, 0) for g in GUIDES[:-1]}
    out = image
    for level in range(logits.shape[0]):
        coefs, q = {"tap_logits": ()}, {}
        if guided:
            q = {**qf, "lum": _log_luminance(x)}
            coefs.update({t: (s * bandwidths[level, i],)
                          for i, (t, s) in enumerate(zip(GUIDE_TERMS, GUIDE_SCALES))})
        out, _ = weighted_sum(kernel_plan(k, 2 ** level, custom_grad, guided), x, None, coefs,
                              {"tap_logits": logits[level]}, q)
        x = jnp.moveaxis(out, -1, 0)
    return out
