"""The "mlp" entry of the method registry: the shipped model ``jaxdenoise/models/mlp.npz``.

Registration reads only the model's header (which buffers it needs); the weights are loaded on
first use. Without a shipped model file nothing is registered, and the CLI falls back to the
classical methods.
"""

from __future__ import annotations

import functools
import importlib.resources
from pathlib import Path

import jax

from jaxdenoise.mlp import model as M

__all__ = ["SHIPPED", "shipped_model", "make_method", "register_shipped"]

SHIPPED = Path(str(importlib.resources.files("jaxdenoise") / "models" / "mlp.npz"))


@functools.lru_cache(maxsize=None)
def shipped_model() -> M.MLPModel:
    """The pretrained model that ships with the package (loaded once).

    The first call may come from inside a ``jax.jit`` trace (``Method.apply``); loading
    eagerly keeps tracers out of the cache."""
    with jax.ensure_compile_time_eval():
        return M.load(SHIPPED)[0]


def _needs(config: M.MLPConfig) -> tuple[str, ...]:
    from jaxdenoise.methods import get_method
    bufs = {n.split(".")[0] for n in config.features if n != "spp"}
    bufs |= set(get_method(config.method).needs)
    return tuple(sorted(bufs - {"color"}))


def make_method(config: M.MLPConfig, load, name: str = "mlp", description: str = ""):
    """A registry Method that denoises with the model ``load()`` returns (config: its static
    configuration, known before loading). It takes no parameters: the network predicts them."""
    from jaxdenoise.methods import Method
    if "spp" in config.features:
        raise ValueError("a model with the 'spp' feature needs the sample count, which "
                         "Method.apply does not pass; use jaxdenoise.mlp.model.denoise")
    desc = description or (f"Kalantari et al. 2015 MLP ({len(config.features)} features, hidden "
                           f"{list(config.hidden)}) predicting per-pixel {config.method} params")
    return Method(name, _needs(config), desc, lambda: {},
                  lambda frame, params: M.denoise(load(), frame))


def register_shipped() -> bool:
    """Register "mlp" (the shipped model) unless already there; False when no model ships."""
    from jaxdenoise.methods import METHODS, register
    if "mlp" in METHODS or not SHIPPED.exists():
        return "mlp" in METHODS
    register(make_method(M.read_config(SHIPPED), shipped_model))
    return True
