"""A per-pixel parameter predictor as a denoiser (Kalantari et al. 2015): network weights, the
features it reads, their normalisation and the filter it drives.

``MLP`` is a ``Denoiser``: the network's weights, the filter it drives (itself a denoiser, whose
parameters are the scale of the predicted ones and the value of the others) and the feature
normalisation are its leaves; ``MLPConfig`` (feature and parameter names, hidden sizes) is
static. It is saved and loaded like every
denoiser (``jaxdenoise.save`` / ``jaxdenoise.load``).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.classical import Filter, JointBilateral
from jaxdenoise.denoiser import Denoised, Denoiser
from jaxdenoise.frame import Frame
from jaxdenoise.mlp import features as F
from jaxdenoise.mlp import network

__all__ = ["MLPConfig", "MLP", "new_model", "predict_params", "params_from_features"]


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static description of a model.

    Attributes:
      features: names of the input features (``features.ALL_FEATURES``), in input order.
      params: names of the predicted parameters of the filter, in output order; its other
        parameters stay at the filter's values.
      hidden: sizes of the hidden layers.
    """
    features: tuple[str, ...]
    params: tuple[str, ...]
    hidden: tuple[int, ...] = (10,)


class MLP(Denoiser):
    """Attributes: weights (network pytree), filter (the Filter whose parameters are predicted:
    its own values scale the predicted ones and fix the others), norm_mean/norm_std ((F,)
    feature normalisation), config (static MLPConfig)."""

    description = "Kalantari et al. 2015 MLP predicting per-pixel joint bilateral parameters"
    weights: dict
    filter: Filter
    norm_mean: jax.Array
    norm_std: jax.Array
    config: MLPConfig = eqx.field(static=True)

    @property
    def defaults(self) -> dict:
        """The filter's parameters: the scale of the predicted ones, the value of the others."""
        return self.filter.parameters()

    @property
    def needs(self) -> tuple[str, ...]:
        bufs = {n.split(".")[0] for n in self.config.features if n != "spp"}
        return tuple(sorted((bufs | set(self.filter.needs)) - {"color"}))

    @property
    def reach(self):
        """The features' window plus the filter's reach (the predicted maps at a tap feed
        the filter there)."""
        inner = self.filter.reach
        return None if inner is None else F.features_reach(self.config.features) + inner

    def parameters(self) -> dict:
        return {}

    def replace(self, **kw) -> "MLP":
        return dataclasses.replace(self, **kw)

    def filter_with(self, params: dict) -> Filter:
        """The filter with (predicted) parameters replacing its own."""
        return self.filter.replace_parameters(**params)

    def __call__(self, frame: Frame) -> Denoised:
        """``frame`` filtered with the parameters the network predicts at every pixel."""
        self.check(frame)
        return self.filter_with(predict_params(self, frame))(frame)


def _n_outputs(params, defaults) -> int:
    return sum(int(np.prod(np.shape(defaults[p]))) or 1 for p in params)


def new_model(key: jax.Array, config: MLPConfig, norm_mean, norm_std,
              filter: Optional[Filter] = None) -> MLP:
    """A freshly initialised model: it predicts ``filter``'s own parameters (default: the
    joint bilateral at its defaults) everywhere until trained."""
    filter = JointBilateral() if filter is None else filter
    defaults = filter.parameters()
    missing = [p for p in config.params if p not in defaults]
    if missing:
        raise ValueError(f"{type(filter).__name__} has no parameter(s) {missing}; "
                         f"it has {sorted(defaults)}")
    weights = network.init(key, len(config.features), _n_outputs(config.params, defaults),
                           config.hidden)
    return MLP(weights, filter, jnp.asarray(norm_mean, jnp.float32),
               jnp.asarray(norm_std, jnp.float32), config)


def params_from_features(model: MLP, raw_features: jax.Array) -> dict:
    """The method's parameters, predicted ones as (H, W) / (L, H, W) maps, from (H, W, F) raw
    features (Kalantari et al. 2015, Eq. 5: the network evaluated per pixel)."""
    x = F.normalise(raw_features, model.norm_mean, model.norm_std)
    z = network.forward(model.weights, x)
    pred = network.to_params(z, model.config.params, model.defaults)
    return {**model.defaults, **pred}


def predict_params(model: MLP, frame: Frame, spp: Optional[float] = None) -> dict:
    """The method's parameters predicted for ``frame`` (FrameError if it lacks a feature)."""
    return params_from_features(model, F.compute_features(frame, model.config.features, spp))
