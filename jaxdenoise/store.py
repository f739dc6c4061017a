"""One file format for every denoiser: fitted filters, the MLP, KPCN.

A file is a small JSON header followed by the leaves, written by
``equinox.tree_serialise_leaves`` (numpy's ``.npy`` records, read back without pickle):

    b"JAXDENOISE\\n" | header length (8 bytes, little endian) | header (UTF-8 JSON) | leaves

The header holds the format and its version, the library version that wrote the file, the
denoiser's structure (its class, static configuration and the shape and dtype of every leaf)
and a free ``meta`` dict (a fit's report, training settings). Loading rebuilds the structure
from the header, so a file is readable without knowing its contents in advance; a file whose
class or configuration this library does not know is refused with a message naming it.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import struct
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .io import atomic_write_bytes

__all__ = ["FORMAT", "VERSION", "StoreError", "save", "load", "read_header", "to_jsonable"]

FORMAT = "jaxdenoise.denoiser"
VERSION = 1
MAGIC = b"JAXDENOISE\n"


class StoreError(ValueError):
    """A file that is not a denoiser file, of another version, or of an unknown class."""


def to_jsonable(x):
    """Arrays as (nested) lists, non-finite floats as strings; for headers and reports."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic, jax.Array)):
        a = np.asarray(x)
        return to_jsonable(a.tolist() if a.ndim else a.item())
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def _static(v, classes):
    """A static field's value as JSON: primitives, tuples, None, registered config dataclasses."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, tuple):
        return {"tuple": [_static(e, classes) for e in v]}
    name = type(v).__name__
    if dataclasses.is_dataclass(v) and classes.get(name) is type(v):
        return {"config": name, "fields": {f.name: _static(getattr(v, f.name), classes)
                                           for f in dataclasses.fields(v)}}
    raise StoreError(f"cannot store a static value of type {type(v).__name__}")


def _unstatic(j, classes):
    if isinstance(j, dict) and "tuple" in j:
        return tuple(_unstatic(e, classes) for e in j["tuple"])
    if isinstance(j, dict) and "config" in j:
        cls = _known(j["config"], classes)
        return cls(**{k: _unstatic(v, classes) for k, v in j["fields"].items()})
    return j


def _known(name, classes):
    if name not in classes:
        raise StoreError(f"the file holds a {name!r}, which this jaxdenoise does not know "
                         f"(known: {', '.join(sorted(classes))})")
    return classes[name]


def _structure(tree, classes):
    """The pytree's shape as JSON: modules, dicts, lists, tuples and array leaves."""
    if isinstance(tree, eqx.Module):
        name = type(tree).__name__
        if classes.get(name) is not type(tree):
            raise StoreError(f"{name} is not a registered denoiser class")
        static, fields = {}, {}
        for f in dataclasses.fields(tree):
            v = getattr(tree, f.name)
            if f.metadata.get("static", False):
                static[f.name] = _static(v, classes)
            else:
                fields[f.name] = _structure(v, classes)
        return {"module": name, "static": static, "fields": fields}
    if isinstance(tree, dict):
        return {"dict": {str(k): _structure(v, classes) for k, v in tree.items()}}
    if isinstance(tree, (list, tuple)):
        return {type(tree).__name__: [_structure(v, classes) for v in tree]}
    if tree is None:
        return None
    a = jnp.asarray(tree)
    return {"array": list(a.shape), "dtype": str(a.dtype)}


def _skeleton(j, classes):
    """The inverse of ``_structure``, with zero arrays as leaves (filled from the file)."""
    if j is None:
        return None
    if "module" in j:
        cls = _known(j["module"], classes)
        static = {k: _unstatic(v, classes) for k, v in j["static"].items()}
        fields = {k: _skeleton(v, classes) for k, v in j["fields"].items()}
        try:
            return cls(**static, **fields)
        except (TypeError, ValueError) as e:
            raise StoreError(f"the file's {j['module']} configuration does not fit this "
                             f"jaxdenoise: {e}") from None
    if "dict" in j:
        return {k: _skeleton(v, classes) for k, v in j["dict"].items()}
    for kind in ("list", "tuple"):
        if kind in j:
            seq = [_skeleton(v, classes) for v in j[kind]]
            return seq if kind == "list" else tuple(seq)
    return jnp.zeros(tuple(j["array"]), j["dtype"])


def save(path, denoiser, classes: dict, meta: dict | None = None) -> Path:
    """Write ``denoiser`` (and a JSON-able ``meta``) to ``path`` atomically."""
    from . import __version__

    header = {"format": FORMAT, "version": VERSION, "jaxdenoise": __version__,
              "tree": _structure(denoiser, classes), "meta": to_jsonable(meta or {})}
    head = json.dumps(header).encode()
    leaves = io.BytesIO()
    eqx.tree_serialise_leaves(leaves, denoiser)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, MAGIC + struct.pack("<Q", len(head)) + head + leaves.getvalue())
    return path


def _read(path) -> tuple[dict, io.BytesIO]:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise StoreError(f"cannot read {path}: {e.strerror or e}") from None
    if not data.startswith(MAGIC) or len(data) < len(MAGIC) + 8:
        raise StoreError(f"{path} is not a jaxdenoise denoiser file")
    n = struct.unpack("<Q", data[len(MAGIC):len(MAGIC) + 8])[0]
    start = len(MAGIC) + 8
    try:
        header = json.loads(data[start:start + n].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StoreError(f"{path}: unreadable header ({e})") from None
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise StoreError(f"{path}: format {header.get('format')!r} version "
                         f"{header.get('version')}; this jaxdenoise reads {FORMAT!r} version "
                         f"{VERSION}")
    return header, io.BytesIO(data[start + n:])


def read_header(path) -> dict:
    """The header of a denoiser file (its structure and meta), without its leaves."""
    return _read(path)[0]


def load(path, classes: dict):
    """(denoiser, meta) from a file written by ``save``."""
    header, rest = _read(path)
    like = _skeleton(header["tree"], classes)
    try:
        tree = eqx.tree_deserialise_leaves(rest, like)
    except Exception as e:  # truncated or altered leaves
        raise StoreError(f"{path}: the leaves do not match the header ({e})") from None
    return tree, header.get("meta", {})
