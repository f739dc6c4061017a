"""OpenEXR and PNG output and EXR input, numpy only.

The EXR reader and writer are the tracer's (``tracer.exr``: the one implementation in the
project; channel names of ../shared/DESIGN.md, bit-exact round trips, atomic writes);
this module gives them their jaxdenoise names and adds ``write_png`` (Pillow). Every other
file the library writes goes through ``atomic_path`` / ``atomic_write_text`` /
``atomic_write_bytes`` (``tracer.atomic``): temporary file beside it, fsync, ``os.replace``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracer.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from tracer.exr import ExrError, read_exr, write_exr

__all__ = ["read_exr", "write_exr", "write_png", "ExrError", "atomic_path", "atomic_write_bytes",
           "atomic_write_text"]


def write_png(path, image_u8: np.ndarray) -> None:
    """Write an 8-bit grey (H, W), RGB (H, W, 3) or RGBA (H, W, 4) image as PNG (Pillow),
    atomically. Tonemapping is the caller's (see ``jaxdenoise.tonemap``); this only encodes."""
    from PIL import Image

    a = np.asarray(image_u8)
    if a.dtype != np.uint8:
        raise ValueError(f"write_png wants uint8 pixels, got {a.dtype}")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)) or 0 in a.shape:
        raise ValueError(f"write_png wants (H, W[, 1|3|4]) pixels, got shape {np.shape(image_u8)}")
    with atomic_path(Path(path), suffix=".png") as tmp:
        Image.fromarray(np.ascontiguousarray(a)).save(tmp, format="PNG")
