"""One render-and-cache: ``render_cached`` renders once and reads the EXR back afterwards.

A cached render is found by a key over everything that decides its pixels: the scene (a
built-in name or a Scene: the digest of its triangles, materials, lights and the cameras the
render uses), the size, spp, seed, every other ``render`` option (defaults filled in) and
``tracer_version()``, a hash of the rendering code, so that a change of the tracer renders
anew while an edit of its documentation does not. The file name starts with the scene, size,
spp and seed (for people) and ends with 12 hex digits of the key. Files are written atomically
(``tracer.atomic``), so two processes rendering the same image, or a killed one, leave a
complete file or none.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import json
from pathlib import Path

import numpy as np

from .exr import CHANNELS, read_exr, write_exr
from .render import Render, render
from .scene import Scene
from .scenes import get_scene

__all__ = ["CACHE_FORMAT", "REFERENCE_SEED", "cached_path", "render_cached", "scene_digest",
           "source_version", "tracer_version"]

CACHE_FORMAT = 3  # bump when what a cached file holds changes
# The seed of a reference render is the noisy render's seed plus this, so that no reference
# shares samples with a noisy render of a small seed.
REFERENCE_SEED = 1_000_003
SOURCE = Path(__file__).resolve().parent
# Options that change how a render runs, never what it gives (bit-identical images).
_NOT_KEYED = {"quiet", "threads", "pool"}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                    and isinstance(body[0].value.value, str)):
                node.body = body[1:] or [ast.Pass()]
    return tree


def rendering_modules(source: Path = SOURCE) -> list[Path]:
    """The files of the package ``source`` reachable from its ``__init__.py`` by relative
    imports (``from .x import``, ``from . import x``), sorted: the code ``import tracer`` runs.
    Modules no render reaches (procedural scene generators, the Mitsuba reference) stay out:
    a procedural scene is keyed by its content instead."""
    seen, todo = set(), [source / "__init__.py"]
    while todo:
        f = todo.pop()
        if f in seen or not f.exists():
            continue
        seen.add(f)
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                names = [node.module] if node.module else [a.name for a in node.names]
                todo += [source / f"{n.split('.')[0]}.py" for n in names]
    return sorted(seen)


def source_version(source: Path) -> str:
    """12 hex digits over the syntax trees, without docstrings, of ``rendering_modules(source)``
    and the cache format (comments and line numbers are not in a tree)."""
    h = hashlib.sha256(f"cache format {CACHE_FORMAT}".encode())
    for f in rendering_modules(Path(source)):
        h.update(str(f.relative_to(source)).encode())
        h.update(ast.dump(_strip_docstrings(ast.parse(f.read_text()))).encode())
    return h.hexdigest()[:12]


@functools.lru_cache(maxsize=None)  # once per process: the code it imported does not change
def tracer_version() -> str:
    """``source_version`` of this tracer: part of every cache key."""
    return source_version(SOURCE)


def scene_digest(scene: Scene, frames=(0,)) -> str:
    """sha256 of what a render of ``scene`` reads: name, per-triangle arrays, lights and the
    cameras of ``frames`` (their headers)."""
    h = hashlib.sha256(scene.name.encode())
    for field in ("tris", "normals", "object_id", "albedo", "alpha", "glossy", "checker",
                  "albedo2", "checker_size", "emission", "table"):
        a = np.ascontiguousarray(getattr(scene, field))
        h.update(f"{field}{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    for f in frames:
        h.update(json.dumps(scene.camera(f).header(), sort_keys=True).encode())
    return h.hexdigest()


def _options(kwargs: dict) -> dict:
    """Every keyed option of ``render`` with its default filled in; refuses the ReSTIR state
    (reservoirs carried between frames cannot be keyed) and per-sample output (not cached)."""
    if kwargs.get("restir") is not None:
        raise ValueError("render_cached cannot key a render that continues a ReSTIR state")
    if kwargs.get("samples"):
        raise ValueError("render_cached keeps no per-sample output; call render(samples=True)")
    params = inspect.signature(render).parameters
    unknown = set(kwargs) - set(params)
    if unknown:
        raise TypeError(f"render has no option(s) {', '.join(sorted(unknown))}")
    return {k: kwargs.get(k, p.default) for k, p in params.items()
            if p.kind is p.KEYWORD_ONLY and k not in _NOT_KEYED | {"restir", "samples"}}


def _buffers(channels: dict) -> dict:
    return {field: np.stack([channels[n] for n in names], axis=-1)
            for field, names in CHANNELS.items() if all(n in channels for n in names)}


def cached_path(scene: str | Scene, cache_dir, **options) -> Path:
    """Where ``render_cached`` keeps the render of ``scene`` with ``options`` in ``cache_dir``
    (whether or not it is there yet)."""
    keyed = _options(options)
    sc = scene if isinstance(scene, Scene) else get_scene(scene)
    frame = keyed["frame"]
    cameras = sorted({frame, max(frame - 1, 0)})  # the render's and, for motion, the previous
    key = hashlib.sha256(json.dumps(
        {"version": tracer_version(), "scene": scene_digest(sc, cameras), "options": keyed},
        sort_keys=True, default=str).encode()).hexdigest()[:12]
    return Path(cache_dir) / (f"{sc.name}_{keyed['width']}x{keyed['height']}_{keyed['spp']}spp"
                              f"_seed{keyed['seed']}_{key}.exr")


def render_cached(scene: str | Scene, *, cache_dir, quiet: bool = True, threads: int = 2,
                  **options) -> Render:
    """``render(scene, **options)``, read from ``cache_dir`` when rendered there before.

    ``options`` are those of ``render`` (``spp``, ``width``, ``height``, ``seed``, ...).
    A render read back has the same buffers, header and jitter, ``stats["seconds"]`` of the
    render that made it and ``stats["cached"] = True``. ``cache_dir=None`` renders without a
    cache.
    """
    if cache_dir is None:
        return render(scene, quiet=quiet, threads=threads, **options)
    path = cached_path(scene, cache_dir, **options)
    if path.is_file():
        channels, header = read_exr(path)
        jitter = tuple(float(v) for v in header["render_jitter"].split(","))
        return Render(_buffers(channels), header,
                      {"seconds": float(header["render_seconds"]), "cached": True}, jitter)
    r = render(scene, quiet=quiet, threads=threads, **options)
    path.parent.mkdir(parents=True, exist_ok=True)
    # as strings: EXR floats are 32-bit
    header = dict(r.header, render_seconds=repr(float(r.stats["seconds"])),
                  render_jitter=",".join(repr(float(j)) for j in r.jitter), cache_key=path.stem)
    write_exr(path, r.channels(), header)
    return r
