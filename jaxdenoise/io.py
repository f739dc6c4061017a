"""OpenEXR and PNG input/output, numpy only (the tracer writes through it without importing JAX).

Channel names follow ../shared/DESIGN.md: ``R,G,B``, ``albedo.R/G/B``, ``normal.X/Y/Z``,
``depth.Z``, ``variance.Y`` and so on. Files written are single-part scanline EXRs (multi-part files are read); float32 channels
stay float32 and ``objectid.ID`` stays uint32, so a write followed by a read is bit-exact.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

__all__ = ["read_exr", "write_exr", "write_png", "ExrError"]

# Header attributes that OpenEXR itself manages; everything else is the caller's metadata.
_STRUCTURAL = {
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder",
    "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type",
    "name", "chunkCount",  # multi-part attributes
}


class ExrError(ValueError):
    """An EXR file that cannot be read or written, with the reason and the path."""


def _openexr():
    import OpenEXR  # imported lazily: numpy-only users of write_png need not have it

    return OpenEXR


def write_exr(path, channels: dict, header: dict | None = None) -> None:
    """Write a single-part EXR with ZIP compression.

    Args:
      path: output file.
      channels: name -> (H, W) array; float16/float32/uint32 are stored as they are, other
        floats as float32, booleans and other integers as uint32. All must share one shape.
      header: extra attributes (str, int, float, or small float arrays such as camera vectors).
        Structural attributes (channels, dataWindow, ...) are managed here and may not be given.

    The caller's arrays are never modified (the OpenEXR binding writes into the arrays it is
    handed, so it gets copies).
    """
    OpenEXR = _openexr()
    if not channels:
        raise ExrError(f"{path}: no channels to write")
    shapes = {name: np.shape(a) for name, a in channels.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        raise ExrError(f"{path}: channels must all be 2-D of one shape, got {shapes}")
    data = {}
    for name, a in channels.items():
        a = np.asarray(a)
        if a.dtype in (np.float16, np.float32, np.uint32):
            a = a.copy(order="C")
        elif np.issubdtype(a.dtype, np.floating):
            a = np.ascontiguousarray(a, dtype=np.float32)
        elif np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
            if np.any(a < 0):
                raise ExrError(f"{path}: integer channel {name!r} has negative values")
            a = np.ascontiguousarray(a, dtype=np.uint32)
        else:
            raise ExrError(f"{path}: channel {name!r} has unsupported dtype {a.dtype}")
        data[name] = a
    attrs = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (header or {}).items():
        if key in _STRUCTURAL:
            raise ExrError(f"{path}: header attribute {key!r} is managed by the writer")
        if isinstance(value, (bool, np.bool_)):
            value = int(value)
        elif isinstance(value, (list, tuple)):
            value = np.asarray(value, dtype=np.float32)
        elif isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating):
            value = value.astype(np.float32)
        elif isinstance(value, np.floating):
            value = float(value)
        elif isinstance(value, np.integer):
            value = int(value)
        attrs[key] = value
    path = Path(path)
    if path.parent and not path.parent.is_dir():
        raise ExrError(f"{path}: directory {path.parent} does not exist")
    try:
        OpenEXR.File(attrs, data).write(str(path))
    except Exception as exc:  # the binding raises bare RuntimeError/TypeError
        raise ExrError(f"{path}: cannot write EXR: {exc}") from exc


def read_exr(path) -> tuple[dict[str, np.ndarray], dict]:
    """Read every channel of a scanline or tiled EXR, of every part of a multi-part file.

    Blender 5 writes multilayer EXRs as multi-part files, one part per pass (the part's
    channels keep their full ``Layer.Pass.X`` names), so all parts are read and merged; parts
    must share one size and not repeat a channel name.

    Returns:
      (channels, header): name -> (H, W) array in the file's own dtype (float16, float32 or
      uint32), and the first part's non-structural attributes (renderer metadata such as
      ``spp``).
    """
    OpenEXR = _openexr()
    path = Path(path)
    if not path.is_file():
        raise ExrError(f"{path}: no such file")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        parts = [(p.name(), {n: np.array(c.pixels) for n, c in p.channels.items()})
                 for p in f.parts]
        header = {k: v for k, v in f.header().items() if k not in _STRUCTURAL}
    except Exception as exc:
        raise ExrError(f"{path}: not a readable EXR file ({exc})") from exc
    channels: dict[str, np.ndarray] = {}
    for part, chans in parts:
        for name, a in chans.items():
            if name in channels:
                raise ExrError(f"{path}: channel {name!r} appears in more than one part")
            if channels and a.shape != next(iter(channels.values())).shape:
                raise ExrError(f"{path}: part {part!r} is {a.shape[1]}x{a.shape[0]}, unlike the "
                               f"first part")
            channels[name] = a
    return channels, header


def _png_chunk(tag: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + tag + payload
            + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF))


def write_png(path, image_u8: np.ndarray) -> None:
    """Write an 8-bit grey (H, W), RGB (H, W, 3) or RGBA (H, W, 4) image as PNG (no dependency).

    Tonemapping is the caller's (see ``jaxdenoise.tonemap``); this only encodes bytes.
    """
    a = np.asarray(image_u8)
    if a.dtype != np.uint8:
        raise ValueError(f"write_png wants uint8 pixels, got {a.dtype}")
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"write_png wants (H, W[, 1|3|4]) pixels, got shape {np.shape(image_u8)}")
    h, w, c = a.shape
    colour_type = {1: 0, 3: 2, 4: 6}[c]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), a.reshape(h, w * c)], axis=1)
    png = (b"\x89PNG\r\n\x1a\n"
           + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0))
           + _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
           + _png_chunk(b"IEND", b""))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(png)
    os.replace(tmp, path)
