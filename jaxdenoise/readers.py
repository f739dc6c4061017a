"""Read a renderer's EXR into a Frame, whatever the renderer called its channels.

Understood layouts (names compared case-insensitively; a name is ``[layer.]pass.component``):

- the tracer's own names (``jaxdenoise.frame.CHANNELS``: ``R,G,B``, ``albedo.R``, ...);
- Blender Cycles multilayer files: ``<ViewLayer>.Combined.R/G/B/A``,
  ``<ViewLayer>.Denoising Albedo.R/G/B``, ``<ViewLayer>.Denoising Normal.X/Y/Z`` (camera
  space), ``<ViewLayer>.Denoising Depth.Z``, with any view-layer name; ``Noisy Image`` is
  preferred over ``Combined`` because Combined is already denoised when it exists;
- Mitsuba 3 ``aov`` integrator output: ``R,G,B``, AOVs named ``albedo``, ``normal`` or ``nn``
  (``.X/Y/Z`` or ``.R/G/B``), ``depth`` or ``dd.y`` (``.T``, ``.Z`` or ``.Y``), ``variance``;
- plain RGB(A) EXRs (colour only), and PFM images (the format of Intel OIDN's
  ``oidnDenoise``), read as plain RGB.

Guide buffers are made safe to filter with, on copies (the caller's arrays are never changed):
albedo is clamped to [0, 1] (Cycles writes radiance into its denoising albedo where a specular
chain reaches a light; OIDN asks for the same clamp), normals are renormalised (averaging over a
pixel's samples shortens them; zero stays zero, marking "no hit"), and NaN/Inf values are an
error unless ``sanitize=True`` replaces them with 0. Each such change is counted in ``notes``.
A jittered render of the tracer gives its camera jitter (header ``jitter_x``, ``jitter_y``) in
``Frame.jitter``, as ``frame_from_render`` does, so that TAA can undo it.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np

from .frame import CHANNELS, Frame, FrameError, validate_frame
from .io import ExrError, read_exr

__all__ = ["Loaded", "ReadError", "read_frame", "read_pfm", "find_fields", "check_size",
           "MAX_PIXELS"]


class ReadError(ValueError):
    """An input that cannot be turned into a valid Frame; the message names file and problem."""


# Other renderers' pass names per field, most preferred first ("" is the bare R,G,B).
_ALIASES: dict[str, tuple[str, ...]] = {
    "color": ("noisy image", "", "combined", "image"),
    "albedo": ("albedo", "denoising albedo"),
    "normal": ("denoising normal", "normal", "nn", "sh_normal", "normals"),
    "depth": ("denoising depth", "depth", "dd.y", "dd", "z"),
    "variance": ("variance", "var"),
}
_COMPONENTS = {3: ("rgb", "xyz"), 1: ("y", "z", "t", "v", "r")}


@dataclasses.dataclass
class Loaded:
    """What ``read_frame`` found.

    Attributes:
      frame: the Frame (float32 copies, guides made safe as described in the module docstring).
      channels: every channel of the input file as read, untouched (to carry into an output).
      header: the input's non-structural header attributes.
      sources: field -> the channel names (or ``file:channel``) it was built from.
      renderer: which layout was recognised ("jaxdenoise tracer", "Blender Cycles", ...).
      notes: one line per change made to the data (clamps, renormalisations, sanitising).
    """

    frame: Frame
    channels: dict
    header: dict
    sources: dict
    renderer: str
    notes: list

    def describe(self) -> list[str]:
        """Human-readable lines: the layout, each buffer found with its channels, the notes."""
        h, w = self.frame.shape
        lines = [f"{self.renderer} EXR, {w}x{h}; buffers found:"]
        for field, names in self.sources.items():
            lines.append(f"  {field:<18} <- {_short(names)}")
        missing = [f for f in ("albedo", "normal", "depth", "variance") if f not in self.sources]
        if missing:
            lines.append(f"  (no {', '.join(missing)})")
        return lines + [f"  note: {n}" for n in self.notes]


def _short(names) -> str:
    """``a.R, a.G, a.B`` -> ``a.R/G/B`` (channel lists of one pass, shown compactly)."""
    splits = [n.rpartition(".") for n in names]
    if len({(p, d) for p, d, _ in splits}) == 1:
        return splits[0][0] + splits[0][1] + "/".join(c for _, _, c in splits)
    return ", ".join(names)


def _split(name: str) -> tuple[str, str]:
    prefix, _, comp = name.rpartition(".")
    return prefix, comp


def _pick(group: dict[str, str], count: int) -> tuple[str, ...] | None:
    """Channel names of ``group`` (lower-case component -> name) in field order, or None."""
    if count == 3:
        for letters in _COMPONENTS[3]:
            if all(c in group for c in letters):
                return tuple(group[c] for c in letters)
        return None
    if len(group) == 1:
        return tuple(group.values())
    for c in _COMPONENTS[1]:
        if c in group:
            return (group[c],)
    return None


def _groups(names) -> dict[tuple[str, str], dict[str, str]]:
    """(layer, lower-case pass) -> {lower-case component: channel name}; a pass is the last
    segment of the name's prefix (layer = the rest) or the whole prefix (no layer)."""
    groups: dict[tuple[str, str], dict[str, str]] = {}
    for name in names:
        prefix, comp = _split(name)
        candidates = {("", prefix.lower())}
        if "." in prefix:
            lay, _, pas = prefix.rpartition(".")
            candidates.add((lay, pas.lower()))
        for key in candidates:
            groups.setdefault(key, {})[comp.lower()] = name
    return groups


def color_layers(names) -> list[str]:
    """The view layers of a multilayer file that hold a colour pass, sorted by name."""
    return sorted({lay for (lay, pas) in _groups(names) if lay and pas in _ALIASES["color"]})


def find_fields(names, *, layer: str | None = None
                ) -> tuple[dict[str, tuple[str, ...]], str | None]:
    """Map channel names onto Frame fields.

    Args:
      names: the file's channel names.
      layer: a view layer to use when the file has several (default: the first with colour).

    Returns:
      (field -> channel names in field order, the layer used or None).
    """
    names = list(names)
    found = {f: c for f, c in CHANNELS.items() if all(n in names for n in c)}
    groups = _groups(names)
    layers = color_layers(names)
    if layer is None:
        layer = "" if "color" in found or not layers else layers[0]
    elif layer not in layers:
        raise ReadError(f"no view layer {layer!r} with colour; "
                        f"layers: {', '.join(layers) or 'none'}")
    for field, aliases in _ALIASES.items():
        if field in found and not (field == "color" and layer):
            continue
        count = len(CHANNELS[field])
        for alias in aliases:
            picked = _pick(groups.get((layer, alias), {}), count)
            if picked:
                found[field] = picked
                break
    return found, layer or None


def _renderer(names, header, layer) -> str:
    if "BlenderMultiChannel" in header or any(".Combined." in n for n in names):
        return "Blender Cycles"
    if str(header.get("generatedBy", "")).startswith("Mitsuba"):
        return "Mitsuba 3"
    if any(n in names for c in list(CHANNELS.values())[1:] for n in c):
        return "jaxdenoise tracer" if "spp" in header else "EXR (tracer channel names)"
    return "plain RGB" if layer is None else "multilayer"


_PFM_HEADER = re.compile(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s")


def read_pfm(path) -> np.ndarray:
    """A PFM image as (H, W, 3) or (H, W, 1) float32, top row first (PFM stores bottom first;
    a negative scale means little-endian)."""
    data = Path(path).read_bytes()
    m = _PFM_HEADER.match(data)
    if m is None:
        raise ReadError(f"{path}: not a readable PFM file")
    c = 3 if m.group(1) == b"PF" else 1
    w, h, scale = int(m.group(2)), int(m.group(3)), float(m.group(4))
    pixels = np.frombuffer(data, "<f4" if scale < 0 else ">f4", count=-1, offset=m.end())
    if pixels.size < w * h * c:
        raise ReadError(f"{path}: PFM file truncated ({pixels.size} of {w * h * c} values)")
    return pixels[:w * h * c].reshape(h, w, c)[::-1].astype(np.float32)


# Larger images are refused before their pixels are read: 16K x 16K float32 RGB is 3 GB.
MAX_PIXELS = 16384 * 16384


def check_size(path, max_pixels: int = MAX_PIXELS) -> None:
    """Refuse an EXR whose header declares more than ``max_pixels`` pixels in any part, from
    the header alone (a forged or mistyped header must not make the reader allocate)."""
    import OpenEXR

    try:
        f = OpenEXR.File(str(path), header_only=True)
        windows = [p.header["dataWindow"] for p in f.parts]
    except Exception:  # unreadable: read_exr names the problem
        return
    for lo, hi in windows:
        w, h = int(hi[0]) - int(lo[0]) + 1, int(hi[1]) - int(lo[1]) + 1
        if w * h > max_pixels:
            raise ReadError(f"{path}: the header declares {w}x{h} pixels, more than the limit "
                            f"of {max_pixels} (--max-pixels)")


def _read(path, what: str | None, max_pixels: int = MAX_PIXELS) -> tuple[dict, dict]:
    if str(path).lower().endswith(".pfm") and Path(path).is_file():
        img = read_pfm(path)
        names = ("R", "G", "B") if img.shape[-1] == 3 else ("Y",)
        return {n: img[..., i] for i, n in enumerate(names)}, {}
    if Path(path).is_file():
        check_size(path, max_pixels)
    try:
        return read_exr(path)
    except ExrError as exc:
        raise ReadError(f"{what}: {exc}" if what else str(exc)) from None


def _aux_from_file(path, field: str, shape, max_pixels: int = MAX_PIXELS
                   ) -> tuple[np.ndarray, tuple[str, ...]]:
    """A 3-channel guide from its own file (oidnDenoise style): its field's names or RGB."""
    channels, _ = _read(path, f"{field} file", max_pixels)
    found, _ = find_fields(channels)
    names = found.get(field) or found.get("color")
    if names is None:
        raise ReadError(f"{field} file {path}: no {field} or R,G,B channels among "
                        f"{', '.join(sorted(channels))}")
    buf = np.stack([np.asarray(channels[n], np.float32) for n in names], axis=-1)
    if buf.shape[:2] != tuple(shape):
        raise ReadError(f"{field} file {path} is {buf.shape[1]}x{buf.shape[0]} but the colour "
                        f"image is {shape[1]}x{shape[0]}")
    return buf, tuple(f"{Path(path).name}:{n}" for n in names)


def _jitter(header: dict):
    """(2,) float32 camera jitter of a jittered render's header, or None."""
    try:
        jitter = np.array([float(header["jitter_x"]), float(header["jitter_y"])], np.float32)
    except (KeyError, TypeError, ValueError):
        return None
    return jitter if np.any(jitter) else None


def read_frame(path, *, albedo=None, normal=None, layer: str | None = None,
               sanitize: bool = False, max_pixels: int = MAX_PIXELS) -> Loaded:
    """Read an EXR (and optional separate albedo/normal EXRs) into a validated Frame.

    Raises:
      ReadError: unreadable file, a header declaring more than ``max_pixels`` pixels, no
        colour channels, guide files of another size, NaN/Inf without ``sanitize``, or any
        problem ``validate_frame`` finds (negative variance...).
    """
    channels, header = _read(path, None, max_pixels)
    notes = []
    found, layer = find_fields(channels, layer=layer)
    others = [name for name in color_layers(channels) if name != layer]
    if layer and others:
        notes.append(f"view layer {layer!r} used (others: {', '.join(others)}; see --layer)")
    if "color" not in found:
        raise ReadError(f"{path}: no colour channels (R,G,B or <layer>.Combined.R/G/B) among "
                        f"{', '.join(sorted(channels)) or 'no channels'}")
    fields = {}
    for field, names in found.items():
        dtype = np.uint32 if field == "objectid" else np.float32
        fields[field] = np.stack([np.asarray(channels[n], dtype) for n in names], axis=-1)
    sources = dict(found)
    shape = fields["color"].shape[:2]
    for field, aux in (("albedo", albedo), ("normal", normal)):
        if aux is not None:
            fields[field], sources[field] = _aux_from_file(aux, field, shape, max_pixels)
    for field, buf in fields.items():
        if field == "objectid":
            continue
        bad = ~np.isfinite(buf)
        if bad.any():
            npx = int(bad.any(axis=-1).sum())
            if not sanitize:
                raise ReadError(f"{path}: {field} has {npx} pixel(s) with NaN or Inf; "
                                f"pass --sanitize to replace them with 0")
            fields[field] = np.where(bad, np.float32(0), buf)
            notes.append(f"sanitize: replaced NaN/Inf with 0 in {npx} {field} pixel(s)")
    if "albedo" in fields:
        a = fields["albedo"]
        out = ((a < 0) | (a > 1)).any(axis=-1)
        if out.any():
            fields["albedo"] = np.clip(a, 0, 1)
            notes.append(f"albedo clamped to [0, 1] in {int(out.sum())} pixel(s) "
                         f"(max was {float(a.max()):.3g})")
    if "normal" in fields:
        n = fields["normal"]
        length = np.linalg.norm(n, axis=-1, keepdims=True)
        defined = length > 1e-6
        fields["normal"] = np.where(defined, n / np.where(defined, length, 1), 0).astype(np.float32)
        off = int((defined & (np.abs(length - 1) > 1e-3)).sum())
        if off:
            notes.append(f"normal renormalised in {off} pixel(s) (averaged over samples)")
    frame = Frame(**fields, jitter=_jitter(header))
    try:
        validate_frame(frame)
    except FrameError as exc:
        raise ReadError(f"{path}: {exc}") from None
    return Loaded(frame, channels, header, sources, _renderer(channels, header, layer), notes)
