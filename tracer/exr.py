"""OpenEXR input/output, numpy only: the one EXR reader and writer of the project.

Channel names follow ../shared/DESIGN.md; ``CHANNELS`` maps a buffer's field name (``color``,
``albedo``, ...) to its channels in order (``R,G,B``, ``albedo.R/G/B``, ...). Files are
single-part scanline EXRs with ZIP compression; float32 channels stay float32 and
``objectid.ID`` stays uint32, so a write followed by a read is bit-exact. Writes are atomic
(``tracer.atomic``): a killed writer leaves the old file or the complete new one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path

__all__ = ["CHANNELS", "ExrError", "read_exr", "sequence_path", "split_channels", "write_exr"]


def sequence_path(path, k: int) -> Path:
    """Frame ``k`` of a sequence written as numbered EXRs: ``path`` with ``_<k:04d>`` before
    its suffix (``out.exr`` -> ``out_0003.exr``)."""
    path = Path(path)
    return path.with_name(f"{path.stem}_{k:04d}{path.suffix}")


# field -> EXR channel names, in channel order (DESIGN.md).
CHANNELS: dict[str, tuple[str, ...]] = {
    "color": ("R", "G", "B"),
    "albedo": ("albedo.R", "albedo.G", "albedo.B"),
    "normal": ("normal.X", "normal.Y", "normal.Z"),
    "depth": ("depth.Z",),
    "variance": ("variance.Y",),
    "direct": ("direct.R", "direct.G", "direct.B"),
    "indirect": ("indirect.R", "indirect.G", "indirect.B"),
    "direct_variance": ("direct_variance.Y",),
    "indirect_variance": ("indirect_variance.Y",),
    "motion": ("motion.X", "motion.Y"),
    "objectid": ("objectid.ID",),
    "roughness": ("roughness.Y",),
}

# Header attributes that OpenEXR itself manages; everything else is the caller's metadata.
STRUCTURAL = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder",
    "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type",
    "name", "chunkCount",  # multi-part attributes
})


class ExrError(ValueError):
    """An EXR file that cannot be read or written, with the reason and the path."""


def split_channels(buffers: dict) -> dict[str, np.ndarray]:
    """field -> (H, W, C) buffer (None: absent) into EXR channel name -> (H, W) view."""
    out = {}
    for field, names in CHANNELS.items():
        buf = buffers.get(field)
        if buf is None:
            continue
        buf = np.asarray(buf)
        for i, name in enumerate(names):
            out[name] = buf[..., i]
    return out


def _openexr():
    import OpenEXR  # imported on first use: a module that only names channels needs none

    return OpenEXR


def _channel_array(path, name: str, a) -> np.ndarray:
    """A C-contiguous copy in a stored dtype (float16/float32/uint32): the OpenEXR binding
    writes into the arrays it is handed, and the caller's must stay as they are."""
    a = np.asarray(a)
    if a.dtype in (np.float16, np.float32, np.uint32):
        return a.copy(order="C")
    if np.issubdtype(a.dtype, np.floating):
        return np.ascontiguousarray(a, dtype=np.float32)
    if np.issubdtype(a.dtype, np.integer) or a.dtype == bool:
        if np.any(a < 0):
            raise ExrError(f"{path}: integer channel {name!r} has negative values")
        return np.ascontiguousarray(a, dtype=np.uint32)
    raise ExrError(f"{path}: channel {name!r} has unsupported dtype {a.dtype}")


def _attribute(value):
    """A header value in a type the OpenEXR binding stores (int, float, str, float32 array)."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (list, tuple)):
        return np.asarray(value, dtype=np.float32)
    if isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating):
        return value.astype(np.float32)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_exr(path, channels: dict, header: dict | None = None) -> None:
    """Write a single-part EXR with ZIP compression, atomically.

    Args:
      path: output file; its folder must exist.
      channels: name -> (H, W) array; float16/float32/uint32 are stored as they are, other
        floats as float32, booleans and other integers as uint32. All must share one shape.
      header: extra attributes (str, int, float, or small float arrays such as camera vectors).
        Structural attributes (channels, dataWindow, ...) are managed here and may not be given.

    The caller's arrays are never modified.
    """
    OpenEXR = _openexr()
    if not channels:
        raise ExrError(f"{path}: no channels to write")
    shapes = {name: np.shape(a) for name, a in channels.items()}
    first = next(iter(shapes.values()))
    if len(first) != 2 or any(s != first for s in shapes.values()):
        raise ExrError(f"{path}: channels must all be 2-D of one shape, got {shapes}")
    data = {name: _channel_array(path, name, a) for name, a in channels.items()}
    attrs = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    for key, value in (header or {}).items():
        if key in STRUCTURAL:
            raise ExrError(f"{path}: header attribute {key!r} is managed by the writer")
        attrs[key] = _attribute(value)
    path = Path(path)
    if path.parent and not path.parent.is_dir():
        raise ExrError(f"{path}: directory {path.parent} does not exist")
    if path.is_dir():
        raise ExrError(f"{path}: is a directory")
    try:
        with atomic_path(path, suffix=".exr") as tmp:
            try:
                OpenEXR.File(attrs, data).write(tmp)
            except Exception as exc:  # the binding raises bare RuntimeError/TypeError
                raise ExrError(f"{path}: cannot write EXR: {exc}") from exc
    except OSError as exc:  # no temporary file could be made, or the rename failed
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
        header = {k: v for k, v in f.header().items() if k not in STRUCTURAL}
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
