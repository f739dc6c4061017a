"""Kernel-predicting convolutional network denoiser (Bako et al. 2017, KPCN) in JAX.

Modules: ``data`` (procedural training pairs, EXR cache), ``inputs`` (network inputs),
``network`` (the fully convolutional net), ``apply`` (per-pixel kernels through the filter
mechanism), ``model`` (trained model, denoising, .npz format), ``train`` (Adam, crops, early
stopping). Importing the package registers the shipped model as the method "kpcn".
"""

from .method import register_shipped
from .model import KPCNModel, denoise, load, save
from .network import KPCNConfig

__all__ = ["KPCNConfig", "KPCNModel", "denoise", "load", "save", "register_shipped"]

register_shipped()
