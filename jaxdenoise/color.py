"""Rec. 709 luminance: the one definition in jaxdenoise (ITU-R BT.709 weights, the tracer's).

``LUMA`` holds the weights as Python floats, which take the dtype of the array they multiply
(a float16 image stays float16); ``LUMA_F32`` is the same as a float32 vector for ``x @``.
``luminance`` works on numpy and JAX arrays alike.
"""

from __future__ import annotations

import numpy as np

from tracer.light_select import REC709_Y

__all__ = ["LUMA", "LUMA_F32", "luminance"]

LUMA: tuple[float, float, float] = tuple(float(w) for w in REC709_Y)
LUMA_F32 = np.asarray(LUMA, np.float32)


def luminance(rgb, axis: int = -1, keepdims: bool = False):
    """Y = 0.2126 R + 0.7152 G + 0.0722 B of ``rgb`` along ``axis`` (3 channels there).

    (..., 3) -> (...) by default; ``keepdims`` keeps a length-1 axis, e.g. (3, H, W) -> (1, H, W)
    with ``axis=0``. Written as three products and two sums, so that XLA fuses it into the
    surrounding elementwise work."""
    if rgb.shape[axis] != 3:
        raise ValueError(f"luminance wants 3 channels on axis {axis}, got shape {rgb.shape}")
    axis = axis % rgb.ndim

    def channel(i):
        index = [slice(None)] * rgb.ndim
        index[axis] = slice(i, i + 1) if keepdims else i
        return rgb[tuple(index)]

    return LUMA[0] * channel(0) + LUMA[1] * channel(1) + LUMA[2] * channel(2)
