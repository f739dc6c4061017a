"""Kalantari et al. 2015: a per-pixel MLP that predicts filter parameters from local features,
trained end to end through the filter (``features``, ``network``, ``model``, ``train``).

Importing this package registers the shipped model as the method "mlp".
"""

from jaxdenoise.mlp.model import MLPConfig, MLPModel, denoise, load, predict_params, save
from jaxdenoise.mlp.method import register_shipped

__all__ = ["MLPConfig", "MLPModel", "denoise", "load", "predict_params", "save",
           "register_shipped"]

register_shipped()
