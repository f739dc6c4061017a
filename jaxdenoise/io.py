"""OpenEXR and PNG output and EXR input, numpy only.

The EXR reader and writer are the tracer's (``tracer.exr``: the one implementation in the
project; channel names of ../shared/DESIGN.md, bit-exact round trips, atomic writes);
this module gives them their jaxdenoise names and adds ``write_png``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tracer.atomic import atomic_path
from tracer.exr import ExrError, read_exr, write_exr

__all__ = ["read_exr", "write_exr", "write_png", "ExrError"]


def write_png(path, image_u8: np.ndarray) -> None:
    """Write an 8-bit grey (H, W), RGB (H, W, 3) or RGBA (H, W, 4) image as PNG, atomically.

    Tonemapping is the caller's (see ``jaxdenoise.tonemap``); this only encodes bytes.
    """
    import zlib
    import struct

    a = np.asarray(image_u8)
    if a.dtype != np.uint8:
        raise ValueError(f"write_png wants uint8 pixels, got {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"write_png wants (H, W[, 1|3|4]) pixels, got shape {np.shape(image_u8)}")

    def chunk(tag: bytes, payload: bytes) -> bytes:
        return (struct.pack(">I", len(payload)) + tag + payload
                + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF))

    h, w, c = a.shape
    color_type = {1: 0, 3: 2, 4: 6}[c]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, w * c)], axis=1)
    png = (b"\x89PNG\r\n\x1a\n"
           + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
           + chunk(b"IEND", b""))
    with atomic_path(Path(path), suffix=".png") as tmp, open(tmp, "wb") as fh:
        fh.write(png)
