"""Kalantari et al. 2015: a per-pixel MLP that predicts filter parameters from local features,
trained end to end through the filter (``features``, ``network``, ``model``, ``train``).

The shipped model is the method "mlp" of ``jaxdenoise.registry``: ``jaxdenoise.load("mlp")``.
"""

from jaxdenoise.mlp.model import MLP, MLPConfig, new_model, predict_params

__all__ = ["MLP", "MLPConfig", "new_model", "predict_params"]
