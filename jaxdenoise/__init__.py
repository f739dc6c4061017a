"""jaxdenoise: differentiable Monte Carlo denoising and filter learning in JAX.

Submodules are imported on first use (``jaxdenoise.io`` and ``jaxdenoise.frame`` need only
numpy and the tracer's ``tracer.exr``, so reading and writing EXRs does not start JAX).
"""

import importlib

__version__ = "0.1.0"

_SUBMODULES = {"io", "frame", "progress"}


def __getattr__(name):
    if name in _SUBMODULES or importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
