"""Kernel-predicting convolutional network denoiser (Bako et al. 2017, KPCN) in JAX.

Modules: ``data`` (procedural training pairs, EXR cache), ``inputs`` (network inputs),
``network`` (the fully convolutional net), ``apply`` (per-pixel kernels through the filter
mechanism), ``model`` (the ``KPCN`` denoiser), ``train`` (training). The shipped model is the
method "kpcn" of ``jaxdenoise.registry``: ``jaxdenoise.load("kpcn")``.
"""

from .model import KPCN, new_model
from .network import KPCNConfig

__all__ = ["KPCN", "KPCNConfig", "new_model"]
