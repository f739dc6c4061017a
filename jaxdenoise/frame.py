"""The Frame: one rendered image and its auxiliary buffers (AOVs), as a JAX pytree.

Every field is an (H, W, C) array (HWC; float32, except ``objectid`` which is uint32) or
``None`` when the source lacks that buffer; ``jitter``, the camera's sub-pixel offset of the
frame, is a (2,) vector; ``samples``, each sample's features, is (H, W, S, SAMPLE_WIDTH).
``Frame`` is a NamedTuple, hence a pytree: it passes through ``jax.jit``, ``jax.vmap`` (stack
frames on a leading axis) and ``jax.grad``.

The channel names of the tracer's EXRs (../shared/DESIGN.md) map onto the fields through
``CHANNELS`` (the table of ``tracer.exr``); ``frame_from_channels`` / ``frame_to_channels``
convert both ways, and ``frame_from_render`` turns a ``tracer.Render`` into a Frame.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from tracer.exr import CHANNELS, split_channels
from tracer.samples import SAMPLE_CHANNELS

__all__ = ["Frame", "CHANNELS", "SAMPLE_WIDTH", "frame_from_channels", "frame_from_render",
           "frame_to_channels", "FrameError", "pack_samples", "sample_slices", "validate_frame",
           "stack_frames"]

# Frame.samples holds the fields of ``tracer.samples.SAMPLE_CHANNELS`` on its last axis, in
# that order: color 0:3, direct 3:6, indirect 6:9, albedo 9:12, normal 12:15, depth 15,
# roughness 16, offset 17:19.
SAMPLE_WIDTH = sum(len(c) for c in SAMPLE_CHANNELS.values())


class FrameError(ValueError):
    """A frame or buffer that is malformed: the message names the field and the problem."""


class Frame(NamedTuple):
    """Colour and optional AOVs, each (H, W, C).

    Attributes:
      color: (H, W, 3) mean radiance, linear HDR.
      albedo: (H, W, 3) reflectance at the first hit.
      normal: (H, W, 3) shading normal at the first hit (unit length where defined).
      depth: (H, W, 1) camera-space z of the first hit.
      variance: (H, W, 1) variance of the pixel mean of luminance (sample variance / spp).
      direct, indirect: (H, W, 3) colour split into direct and indirect light.
      direct_variance, indirect_variance: (H, W, 1) their luminance variances.
      motion: (H, W, 2) screen-space offset in pixels to the previous frame.
      objectid: (H, W, 1) uint32 object index at the first hit.
      roughness: (H, W, 1) material roughness at the first hit.
      jitter: (2,) the camera's sub-pixel jitter (x, y) in pixels, |jitter| < 1 (the tracer's
        ``Render.jitter``; TAA undoes it), or None for an un-jittered camera.
      samples: (H, W, S, SAMPLE_WIDTH) each of the pixel's S samples (``tracer.samples``:
        ``render(samples=True)``, ``jaxdenoise.samples.read_samples``), the fields packed on
        the last axis (``sample_slices``), or None.
    """

    color: np.ndarray
    albedo: Optional[np.ndarray] = None
    normal: Optional[np.ndarray] = None
    depth: Optional[np.ndarray] = None
    variance: Optional[np.ndarray] = None
    direct: Optional[np.ndarray] = None
    indirect: Optional[np.ndarray] = None
    direct_variance: Optional[np.ndarray] = None
    indirect_variance: Optional[np.ndarray] = None
    motion: Optional[np.ndarray] = None
    objectid: Optional[np.ndarray] = None
    roughness: Optional[np.ndarray] = None
    jitter: Optional[np.ndarray] = None
    samples: Optional[np.ndarray] = None

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the frame."""
        return tuple(self.color.shape[-3:-1])

    def present(self) -> tuple[str, ...]:
        """Names of the fields that hold a buffer."""
        return tuple(k for k, v in self._asdict().items() if v is not None)

    def require(self, *names: str) -> None:
        """Raise a FrameError naming every requested buffer that this frame lacks."""
        missing = [n for n in names if getattr(self, n) is None]
        if missing:
            raise FrameError(f"frame lacks buffer(s) {', '.join(missing)}; "
                             f"it has {', '.join(self.present())}")


def frame_from_channels(channels: dict[str, np.ndarray]) -> Frame:
    """Build a Frame from EXR channels named as in DESIGN.md (other channels are ignored).

    A field is filled when all its channels are present; a field with only some of its channels
    is an error naming the missing ones.
    """
    fields = {}
    for field, names in CHANNELS.items():
        have = [n for n in names if n in channels]
        if not have:
            continue
        if len(have) != len(names):
            missing = [n for n in names if n not in channels]
            raise FrameError(f"buffer {field!r} is incomplete: missing channel(s) {missing}")
        dtype = np.uint32 if field == "objectid" else np.float32
        fields[field] = np.stack([np.asarray(channels[n], dtype=dtype) for n in names], axis=-1)
    if "color" not in fields:
        raise FrameError(f"no colour channels R, G, B among {sorted(channels)}")
    return Frame(**fields)


def frame_to_channels(frame: Frame) -> dict[str, np.ndarray]:
    """The inverse of ``frame_from_channels``: field buffers split into named (H, W) channels."""
    return split_channels(frame._asdict())


def sample_slices() -> dict[str, slice]:
    """field of ``tracer.samples.SAMPLE_CHANNELS`` -> its slice of Frame.samples' last axis."""
    out, i = {}, 0
    for field, names in SAMPLE_CHANNELS.items():
        out[field] = slice(i, i + len(names))
        i += len(names)
    return out


def pack_samples(samples) -> np.ndarray:
    """A ``tracer.samples.SampleBuffers`` (fields (H, W, S, C)) -> the (H, W, S, SAMPLE_WIDTH)
    float32 array of Frame.samples (a new array)."""
    missing = [f for f in SAMPLE_CHANNELS if getattr(samples, f) is None]
    if missing:
        raise FrameError(f"samples lack field(s) {', '.join(missing)}")
    return np.concatenate([np.asarray(getattr(samples, f), np.float32) for f in SAMPLE_CHANNELS],
                          axis=-1)


def frame_from_render(render) -> Frame:
    """The Frame of a ``tracer.Render`` (its ``buffers``: field -> (H, W, C) numpy array, the
    tracer's float32 and uint32 arrays, not copied; a jittered render's ``jitter``; the samples
    of ``render(samples=True)``, packed by ``pack_samples``)."""
    jitter = tuple(getattr(render, "jitter", (0.0, 0.0)))
    samples = getattr(render, "samples", None)
    return Frame(**render.buffers,
                 jitter=np.asarray(jitter, np.float32) if any(jitter) else None,
                 samples=None if samples is None else pack_samples(samples))


_CHANNEL_COUNT = {field: len(names) for field, names in CHANNELS.items()}


def validate_frame(frame: Frame, *, normal_tolerance: float = 1e-2,
                   allow_nonfinite: bool = False) -> Frame:
    """Check a frame and raise a FrameError naming the first problem found.

    Checks: every buffer is (H, W, C) with the channel count of its field and the colour's H, W;
    float buffers are finite (unless ``allow_nonfinite``); variances are non-negative; normals
    are unit length within ``normal_tolerance`` where they are non-zero (zero marks "no hit").
    Returns the frame unchanged, so that ``validate_frame(f)`` can be used inline.
    """
    color = np.asarray(frame.color)
    if color.ndim != 3:
        raise FrameError(f"color must be (H, W, 3), got shape {color.shape}")
    h, w = color.shape[:2]
    if h < 1 or w < 1:
        raise FrameError(f"color is empty: shape {color.shape}")
    for field, buf in frame._asdict().items():
        if buf is None:
            continue
        a = np.asarray(buf)
        if field == "jitter":
            if a.shape != (2,) or not np.all(np.isfinite(a)) or np.abs(a).max() >= 1:
                raise FrameError(f"jitter must be (2,), finite and below 1 pixel, got {a!r}")
            continue
        if field == "samples":
            if a.ndim != 4 or a.shape[3] != SAMPLE_WIDTH or a.shape[2] < 1:
                raise FrameError(f"samples must be (H, W, S, {SAMPLE_WIDTH}) with S >= 1, got "
                                 f"shape {a.shape}")
        else:
            c = _CHANNEL_COUNT[field]
            if a.ndim != 3 or a.shape[2] != c:
                raise FrameError(f"{field} must be (H, W, {c}), got shape {a.shape}")
        if a.shape[:2] != (h, w):
            raise FrameError(f"{field} is {a.shape[0]}x{a.shape[1]} but color is {h}x{w}")
        if field == "objectid":
            continue
        if not allow_nonfinite:
            bad = ~np.isfinite(a)
            if bad.any():
                raise FrameError(f"{field} has {int(bad.sum())} NaN or Inf value(s)")
        if field.endswith("variance") and np.nanmin(a) < 0:
            raise FrameError(f"{field} has negative values (min {float(np.nanmin(a)):.3g})")
        if field == "normal":
            length = np.linalg.norm(a, axis=-1)
            defined = length > 0
            off = np.abs(length[defined] - 1.0)
            if off.size and off.max() > normal_tolerance:
                raise FrameError(f"normal is not unit length: {int((off > normal_tolerance).sum())} "
                                 f"pixel(s) off by more than {normal_tolerance} (max {off.max():.3g})")
    return frame


def stack_frames(frames) -> Frame:
    """A list of T Frames -> one Frame whose buffers are (T, H, W, C) jnp arrays (the jitter
    (T, 2)): a sequence for ``temporal``, a batch for fitting and training. A field must be
    present in all frames or in none (a FrameError names it)."""
    import jax.numpy as jnp  # reading and writing frames does not start JAX

    if not frames:
        raise FrameError("empty frame sequence")
    fields = {}
    for name in Frame._fields:
        bufs = [getattr(f, name) for f in frames]
        have = [b is not None for b in bufs]
        if any(have) and not all(have):
            raise FrameError(f"buffer {name!r} is present in only {sum(have)} of {len(bufs)} frames")
        if all(have):
            fields[name] = jnp.stack([jnp.asarray(b) for b in bufs])
    return Frame(**fields)
