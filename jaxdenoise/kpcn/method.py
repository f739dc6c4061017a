"""The "kpcn" entry of the method registry: the shipped model ``jaxdenoise/models/kpcn.npz``,
loaded on first use. Without the model file nothing is registered."""

from __future__ import annotations

import functools
import importlib.resources
from pathlib import Path

import jax

from . import model as M

__all__ = ["SHIPPED", "shipped_model", "make_method", "register_shipped"]

SHIPPED = Path(str(importlib.resources.files("jaxdenoise") / "models" / "kpcn.npz"))
NEEDS = ("albedo", "normal", "depth")


@functools.lru_cache(maxsize=None)
def shipped_model() -> M.KPCNModel:
    """The shipped model (loaded once). The first call may come from inside a ``jax.jit``
    trace (``Method.apply``); loading eagerly keeps tracers out of the cache."""
    with jax.ensure_compile_time_eval():
        return M.load(SHIPPED)[0]


def make_method(load, name: str = "kpcn"):
    """A parameter-free registry Method denoising with the model ``load()`` returns."""
    from jaxdenoise.methods import Method
    return Method(name, NEEDS, "kernel-predicting CNN (Bako et al. 2017), 3 levels of 5x5 "
                  "per-pixel kernels (guided by normal, depth and luminance) on demodulated "
                  "direct and indirect light",
                  lambda: {}, lambda frame, params: M.denoise(load(), frame))


def register_shipped() -> bool:
    """Register "kpcn" unless already there; False when no model ships."""
    from jaxdenoise.methods import METHODS, register
    if "kpcn" not in METHODS and SHIPPED.exists():
        register(make_method(shipped_model))
    return "kpcn" in METHODS
