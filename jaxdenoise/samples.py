"""Read the tracer's per-sample EXRs (``tracer render --samples``) into (H, W, S, C) arrays.

The layout is ``tracer.samples``': a file ``NAME.samples.exr`` beside the render ``NAME.exr``
whose channels are the render's channel names prefixed by the sample index, ``s<k>.``
(``s0.R``, ``s0.albedo.R``, ..., ``s1.R``, ...), with the sample count in its header
(``samples``). ``read_samples`` takes either file: given the render, it reads the sample file
its header names (``sample_file``) or, failing that, the one beside it, and checks that both
come from one render (seed, spp, frame, size).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from tracer.samples import MAX_SAMPLES, SAMPLE_CHANNELS, SampleBuffers, samples_path

from .io import ExrError, read_exr
from .readers import ReadError, check_size

__all__ = ["LoadedSamples", "read_samples", "with_samples"]

_SAMPLE_NAME = re.compile(r"s(\d+)\.(.+)")
# header attributes a render and its sample file must agree on
_SAME_RENDER = ("scene", "seed", "spp", "frame", "width", "height")


@dataclasses.dataclass
class LoadedSamples:
    """What ``read_samples`` found: ``samples`` (a ``tracer.samples.SampleBuffers`` of float32
    (H, W, S, C) arrays, fresh copies; a field the file lacks is None), ``header`` (the sample
    file's attributes) and ``path`` (the sample file read)."""

    samples: SampleBuffers
    header: dict
    path: Path


def _header_channels(path: Path) -> tuple[list[str], dict, tuple[int, int]]:
    """Channel names, attributes and (H, W) from the header alone (no pixels read)."""
    import OpenEXR

    try:
        part = OpenEXR.File(str(path), header_only=True).parts[0]
        (x0, y0), (x1, y1) = part.header["dataWindow"]
        names = [c.name for c in part.header["channels"]]
    except Exception as exc:  # noqa: BLE001  (the binding raises bare RuntimeError)
        raise ReadError(f"{path}: not a readable EXR file ({exc})") from None
    return names, dict(part.header), (int(y1) - int(y0) + 1, int(x1) - int(x0) + 1)


def _indices(names) -> dict[int, set[str]]:
    """sample index -> the channel names (without ``s<k>.``) it has."""
    out: dict[int, set[str]] = {}
    for name in names:
        m = _SAMPLE_NAME.fullmatch(name)
        if m:
            out.setdefault(int(m.group(1)), set()).add(m.group(2))
    return out


def _sample_file(path: Path) -> Path:
    """The sample file for ``path``: itself if it has per-sample channels, else the one its
    header names or the one beside it; ReadError when there is none."""
    names, header, _ = _header_channels(path)
    if _indices(names):
        return path
    named = header.get("sample_file")
    side = path.with_name(str(named)) if named else samples_path(path)
    if not side.is_file():
        raise ReadError(f"{path}: no per-sample channels (s0.R, s0.G, ...) and no sample file "
                        f"{side.name} beside it; render with `tracer render ... --samples`")
    side_names, side_header, _ = _header_channels(side)
    if not _indices(side_names):
        raise ReadError(f"{side}: no per-sample channels (s0.R, s0.G, ...)")
    differ = [k for k in _SAME_RENDER
              if k in header and k in side_header and header[k] != side_header[k]]
    if differ:
        raise ReadError(f"{side} is not the sample file of {path}: they differ in "
                        + ", ".join(f"{k} ({side_header[k]} against {header[k]})" for k in differ))
    return side


def read_samples(path, *, max_samples: int = MAX_SAMPLES) -> LoadedSamples:
    """Read the per-sample arrays of a tracer render (its EXR or its ``.samples.exr``).

    Returns a LoadedSamples whose ``samples`` fields are float32 (H, W, S, C), S the sample
    count; ``color`` is required, every other field of ``tracer.samples.SAMPLE_CHANNELS`` is
    read where present and None where no sample has it.

    Raises:
      ReadError: no such or unreadable file; no per-sample channels and no sample file; a
        sample file of another render; sample indices not 0 .. S-1, samples with different
        channels, a header ``samples`` other than S; more than ``max_samples`` samples
        (H x W x S, refused from the header before the pixels are read); a field's channels
        incomplete; NaN or Inf anywhere.
    """
    path = Path(path)
    if not path.is_file():
        raise ReadError(f"{path}: no such file")
    path = _sample_file(path)
    names, header, (h, w) = _header_channels(path)
    check_size(path)
    index = _indices(names)
    count = len(index)
    if sorted(index) != list(range(count)):
        missing = sorted(set(range(max(index) + 1)) - set(index))
        raise ReadError(f"{path}: sample indices are not 0 .. {count - 1}: missing "
                        + ", ".join(f"s{k}" for k in missing[:8]))
    first = index[0]
    for k, chans in index.items():
        if chans != first:
            odd = sorted(chans ^ first)
            raise ReadError(f"{path}: sample s{k} has other channels than s0 "
                            f"({', '.join(odd[:6])}): inconsistent sample counts per channel")
    declared = header.get("samples")
    if declared is not None and int(declared) != count:
        raise ReadError(f"{path}: the header declares {declared} samples, the channels hold "
                        f"{count}")
    if h * w * count > max_samples:
        raise ReadError(f"{path}: {w}x{h} pixels x {count} samples is more than the limit of "
                        f"{max_samples} samples")
    if not set(SAMPLE_CHANNELS["color"]) <= first:
        raise ReadError(f"{path}: the samples have no colour channels (s0.R, s0.G, s0.B)")
    try:
        channels, header = read_exr(path)
    except ExrError as exc:
        raise ReadError(str(exc)) from None
    fields = {}
    for field, chans in SAMPLE_CHANNELS.items():
        have = [c in first for c in chans]
        if not any(have):
            fields[field] = None
            continue
        if not all(have):
            raise ReadError(f"{path}: {field} lacks channel(s) "
                            + ", ".join(c for c, ok in zip(chans, have) if not ok))
        buf = np.empty((h, w, count, len(chans)), np.float32)
        for s in range(count):
            for i, c in enumerate(chans):
                buf[:, :, s, i] = channels[f"s{s}.{c}"]
        bad = ~np.isfinite(buf)
        if bad.any():
            raise ReadError(f"{path}: {field} has NaN or Inf in {int(bad.any(axis=-1).sum())} "
                            "sample(s)")
        fields[field] = buf
    return LoadedSamples(SampleBuffers(**fields), header, path)


def with_samples(frame, path):
    """``frame`` (a Frame read from the render ``path``) with ``Frame.samples`` from the
    render's per-sample file (``read_samples``, packed by ``frame.pack_samples``).

    Raises:
      ReadError: as ``read_samples``; samples of another size than the frame.
    """
    from .frame import pack_samples

    found = read_samples(path)
    packed = pack_samples(found.samples)
    (h, w) = frame.shape
    if packed.shape[:2] != (h, w):
        raise ReadError(f"{found.path}: samples of {packed.shape[1]}x{packed.shape[0]} pixels "
                        f"for an image of {w}x{h}")
    return frame._replace(samples=packed)
