"""The display transform used by PNG previews and by PSNR/SSIM: one stated operator.

    tonemap(x) = srgb(clip(x * 2^exposure, 0, 1)),

with srgb the IEC 61966-2-1 transfer function (linear below 0.0031308, else
1.055 x^(1/2.4) - 0.055). HDR values above 1 clip, as they do on a display.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def srgb(x):
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1] (differentiable, finite at 0)."""
    lin = 12.92 * x
    # the power only sees values >= 0.0031308, so its gradient stays finite
    powed = 1.055 * jnp.power(jnp.maximum(x, 0.0031308), 1.0 / 2.4) - 0.055
    return jnp.where(x <= 0.0031308, lin, powed)


def tonemap(x, exposure=0.0):
    """Linear HDR (..., 3) -> display values in [0, 1]: sRGB of clip(x * 2^exposure, 0, 1)."""
    return srgb(jnp.clip(jnp.asarray(x) * 2.0 ** exposure, 0.0, 1.0))


def to_png8(x, exposure=0.0) -> np.ndarray:
    """Linear HDR (H, W, 3) -> uint8 display pixels (rounded), for ``jaxdenoise.io.write_png``.

    NaN pixels become 0."""
    t = np.asarray(tonemap(jnp.nan_to_num(jnp.asarray(x, jnp.float32)), exposure))
    return np.round(t * 255.0).astype(np.uint8)
