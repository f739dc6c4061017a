"""Builds jaxdenoise's optional C++ kernels (jaxdenoise/kernels/weighted_sum.cc) against the
XLA FFI headers that jaxlib ships (what ``jax.ffi.include_dir()`` returns). The extension is
optional: without a compiler or the headers the install still succeeds and the filters run
on the XLA path (``jaxdenoise.filters.kernel_path()`` says which).

``JAXDENOISE_MARCH`` sets gcc's ``-march`` (default ``native``: the library is built on the
machine that runs it; e.g. ``x86-64-v3`` for a portable build)."""

import os

from setuptools import Extension, setup


def ffi_include_dir():
    """jaxlib's bundled headers (jax.ffi.include_dir() without importing jax), or None."""
    try:
        import jaxlib
    except ImportError:
        return None
    root = os.path.dirname(os.path.abspath(jaxlib.__file__)) if jaxlib.__file__ else \
        list(jaxlib.__path__)[0]
    inc = os.path.join(root, "include")
    return inc if os.path.isfile(os.path.join(inc, "xla", "ffi", "api", "ffi.h")) else None


def extensions():
    inc = ffi_include_dir()
    if inc is None:
        print("jaxdenoise: jaxlib's XLA FFI headers not found; the filters' kernels are not "
              "built (the XLA path runs)")
        return []
    march = os.environ.get("JAXDENOISE_MARCH", "native")
    return [Extension(
        "jaxdenoise.kernels._weighted_sum", ["jaxdenoise/kernels/weighted_sum.cc"],
        depends=["jaxdenoise/kernels/common.h", "jaxdenoise/kernels/factors.h",
                 "jaxdenoise/kernels/fused.h"],
        include_dirs=[inc], language="c++", optional=True,
        # -fno-math-errno / -fno-trapping-math let gcc vectorise min, max, floor and selects;
        # the kernels' exp and log are their own polynomials, so no -ffast-math is needed.
        # -fno-wrapv undoes Python's -fwrapv, under which gcc leaves loops over channels-last
        # rows scalar (their index arithmetic could wrap); the kernels never rely on wrapping.
        extra_compile_args=["-std=c++17", "-O3", f"-march={march}", "-fopenmp-simd", "-fno-math-errno",
                            "-fno-trapping-math", "-fno-wrapv", "-Wno-attributes",
                            "-Wno-return-type"])]


setup(ext_modules=extensions())
