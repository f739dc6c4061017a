"""jaxdenoise: differentiable Monte Carlo denoising and filter learning in JAX.

    import jaxdenoise
    out = jaxdenoise.denoise("render.exr").color      # (H, W, 3), the best method the file allows
    d = jaxdenoise.load("joint_bilateral")             # any method or denoiser file
    jaxdenoise.save("mine.jdn", d)

Every denoiser is an ``equinox.Module`` called on a ``Frame`` (``jaxdenoise.denoiser``);
``jaxdenoise.registry`` lists the named ones. Submodules are imported on first use, so that
``import jaxdenoise`` stays quick (the command line's ``--help`` does not start JAX).
"""

import importlib

__version__ = "0.2.0"

_FRONT_DOOR = {"denoise": "api", "load": "api", "save": "api", "Frame": "frame",
               "Denoised": "denoiser", "Denoiser": "denoiser"}


def __getattr__(name):
    if name in _FRONT_DOOR:
        return getattr(importlib.import_module(f"{__name__}.{_FRONT_DOOR[name]}"), name)
    if importlib.util.find_spec(f"{__name__}.{name}") is not None:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["denoise", "load", "save", "Frame", "Denoised", "Denoiser", "__version__"]
