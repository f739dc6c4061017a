"""Saved parameters: a small JSON (readable; maps as nested lists) or an .npz (compact maps).

Both hold the method name, the parameter arrays and optionally the fit report, and are what
``jaxdenoise denoise --params FILE`` reads through ``load_params``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)) or hasattr(x, "__array__"):
        a = np.asarray(x)
        return a.tolist() if a.ndim else a.item()
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def save_params(path, method: str, params: dict, report: dict | None = None) -> Path:
    """Write ``params`` (name -> positive array) for ``method`` to a .json or .npz file."""
    path = Path(path)
    arrays = {n: np.asarray(v, np.float32) for n, v in params.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        extra = {"__method__": np.array(method), "__report__": np.array(json.dumps(
            _jsonable(report or {})))}
        np.savez(path, **arrays, **extra)
    elif path.suffix == ".json":
        doc = {"method": method, "params": _jsonable(arrays)}
        if report is not None:
            doc["report"] = _jsonable(report)
        path.write_text(json.dumps(doc, indent=1))
    else:
        raise ValueError(f"parameter file must end in .json or .npz, got {path}")
    return path


def load_params(path) -> tuple[str, dict]:
    """(method name, params dict of float32 arrays) from a file written by ``save_params``."""
    import jax.numpy as jnp
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path) as z:
                method = str(z["__method__"]) if "__method__" in z else None
                params = {k: z[k] for k in z.files if not k.startswith("__")}
        else:
            doc = json.loads(path.read_text())
            method, params = doc.get("method"), doc.get("params", {})
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"cannot read parameter file {path}: {e}") from e
    if not method:
        raise ValueError(f"parameter file {path} names no method")
    out = {}
    for k, v in params.items():
        a = np.asarray(v, np.float32)
        if not np.all(np.isfinite(a)) or np.any(a <= 0):
            raise ValueError(f"parameter {k!r} in {path} must be positive and finite")
        out[k] = jnp.asarray(a)
    return method, out
