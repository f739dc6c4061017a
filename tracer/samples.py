"""Per-sample output of a render (``render(..., samples=True)``) and its EXR layout.

A ``SampleBuffers`` holds what each camera path of a pixel saw, before the pixel averages
them: S = spp samples per pixel, every field a float32 array (H, W, S, C). Sample s of pixel
(y, x) is path key ``path_keys(stream, y * W + x, s)`` of the render: the same paths whose sums
make the pixel buffers, so the mean over S of ``color``, ``direct``, ``indirect``, ``albedo``,
``depth`` and ``roughness`` is the pixel buffer of that name (to float32 rounding; the pixel
normal is the normalised mean of the sample normals).

EXR layout (``write_samples``, ``samples_path``): one single-part file beside the render's EXR,
``NAME.samples.exr`` for ``NAME.exr``, whose channels are the main file's names (DESIGN.md)
prefixed by the sample index: ``s0.R, s0.G, s0.B, s0.direct.R, ..., s0.roughness.Y,
s0.offset.X, s0.offset.Y, s1.R, ...``; its header is the render's plus ``samples`` (= S) and
``sample_fields``. A separate file keeps the main EXR as every reader knows it (a reader that
takes ``s0`` for a view layer would otherwise pick a sample for the pixel colour) and lets a
pixel-only user skip the S-times larger data. The sample file is written before the main one,
each atomically, and carries the render's seed, spp, frame and size, so a reader can tell a
stale sample file from one of its render.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from .exr import CHANNELS, write_exr

__all__ = ["MAX_SAMPLES", "SAMPLE_CHANNELS", "SAMPLE_FLOATS", "SampleBuffers", "check_samples",
           "sample_channels", "samples_path", "write_samples"]

# field -> channel names within one sample's layer: the main file's names (DESIGN.md), plus the
# sample's position inside its pixel.
SAMPLE_CHANNELS: dict[str, tuple[str, ...]] = {
    **{f: CHANNELS[f] for f in ("color", "direct", "indirect", "albedo", "normal", "depth",
                                "roughness")},
    "offset": ("offset.X", "offset.Y"),
}
SAMPLE_FLOATS = sum(len(c) for c in SAMPLE_CHANNELS.values())  # float32 values per sample: 19
# Refuse per-sample output above this many samples (width * height * spp): 2^24 samples hold
# 1.3 GB of SampleBuffers, and the render needs about twice that while it transposes them.
MAX_SAMPLES = 1 << 24


class SampleBuffers(NamedTuple):
    """Each sample of each pixel, float32 (H, W, S, C), S = spp:

    color (C = 3): the sample's radiance, direct + indirect; direct, indirect (3): its split;
    albedo (3), normal (3, unit, or 0 for a miss), depth (1), roughness (1): at its first hit,
    with the pixel buffers' conventions for misses and emitters (the render's header);
    offset (2): the sample's position inside its pixel, (x, y) in [0, 1), before the camera's
    sub-pixel jitter (``Render.jitter``)."""

    color: np.ndarray
    direct: np.ndarray
    indirect: np.ndarray
    albedo: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    roughness: np.ndarray
    offset: np.ndarray

    @property
    def spp(self) -> int:
        return self.color.shape[2]


def check_samples(width: int, height: int, spp: int, limit: int = MAX_SAMPLES) -> None:
    """Raise ValueError if per-sample output of a width x height render at spp is over
    ``limit`` samples (before any tracing or allocation)."""
    n = width * height * spp
    if n > limit:
        raise ValueError(f"samples=True at {width}x{height} and {spp} spp would hold {n} samples "
                         f"({n * SAMPLE_FLOATS * 4 / 1e9:.1f} GB), more than the limit of {limit} "
                         f"({limit * SAMPLE_FLOATS * 4 / 1e9:.1f} GB); render fewer pixels or "
                         "samples")


def samples_path(path) -> Path:
    """The per-sample file of the render EXR ``path``: ``NAME.samples.exr`` for ``NAME.exr``."""
    path = Path(path)
    return path.with_name(f"{path.stem}.samples{path.suffix}")


def sample_channels(samples: SampleBuffers) -> dict[str, np.ndarray]:
    """EXR channel name (``s<k>.<channel>``) -> (H, W) view, sample by sample, in field order."""
    out = {}
    for s in range(samples.spp):
        for field, names in SAMPLE_CHANNELS.items():
            buf = getattr(samples, field)
            for i, name in enumerate(names):
                out[f"s{s}.{name}"] = buf[:, :, s, i]
    return out


def write_samples(path, samples: SampleBuffers, header: dict) -> None:
    """Write ``samples`` as the per-sample EXR ``path`` (the layout of this module's docstring),
    atomically; ``header``: the render's attributes (``samples``, ``sample_fields`` added)."""
    fields = ",".join(f"{f}:{'/'.join(n)}" for f, n in SAMPLE_CHANNELS.items())
    write_exr(path, sample_channels(samples),
              dict(header, samples=samples.spp, sample_fields=fields))
