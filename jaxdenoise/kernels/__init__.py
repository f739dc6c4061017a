"""Fused CPU kernels of ``jaxdenoise.filters.core.weighted_sum`` (``weighted_sum.cc``), called
through the XLA FFI.

The C++ library is built at install time (``setup.py``, an optional extension); when it is
absent, fails to load, or ``JAXDENOISE_KERNELS=0`` is set, every weighted sum runs on the XLA
path (``core._forward``/``core._bwd``), which is also the path on every non-CPU platform and
for plans the kernels do not cover (``weighted_sum.supported``).
"""

from __future__ import annotations

import ctypes
import importlib.util
import os

import jax

ENV_DISABLE = "JAXDENOISE_KERNELS"  # "0": use the XLA path everywhere
LIBRARY = "jaxdenoise.kernels._weighted_sum"
TARGETS = {"fwd": "jaxdenoise_weighted_sum_fwd", "bwd": "jaxdenoise_weighted_sum_bwd"}
_SYMBOLS = {"fwd": "JaxdenoiseWeightedSumFwd", "bwd": "JaxdenoiseWeightedSumBwd"}
_loaded: dict = {}


def _load() -> tuple[bool, str]:
    """Load the library and register its FFI targets for the CPU platform, once per process.
    Returns (loaded, where from or why not)."""
    if "state" not in _loaded:
        try:
            spec = importlib.util.find_spec(LIBRARY)
            if spec is None or not spec.origin:
                raise OSError("extension not built (pip install -e . builds it)")
            lib = ctypes.CDLL(spec.origin)
            for key, name in TARGETS.items():
                jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, _SYMBOLS[key])),
                                            platform="cpu")
            _loaded["state"] = (True, spec.origin)
        except (OSError, AttributeError, ImportError) as e:
            _loaded["state"] = (False, str(e))
    return _loaded["state"]


def enabled() -> bool:
    """Whether weighted sums on CPU use the kernels (built, loaded, not disabled by the
    environment). Read at trace time: a function already jitted keeps its path."""
    return os.environ.get(ENV_DISABLE, "1") != "0" and _load()[0]


def kernel_path() -> str:
    """'ffi' when CPU weighted sums run the fused kernels, else 'xla' with the reason, e.g.
    'xla (disabled by JAXDENOISE_KERNELS=0)'. Plans the kernels do not cover run on XLA
    either way (``weighted_sum.supported``)."""
    if os.environ.get(ENV_DISABLE, "1") == "0":
        return f"xla (disabled by {ENV_DISABLE}=0)"
    ok, where = _load()
    return "ffi" if ok else f"xla ({where})"
