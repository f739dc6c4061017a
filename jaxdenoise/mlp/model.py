"""A per-pixel parameter predictor as a denoiser (Kalantari et al. 2015): network weights, the
features it reads, their normalisation and the filter it drives.

``MLP`` is a ``Denoiser``: weights, the filter's default parameters (the scale of the predicted
ones, the value of the others) and the normalisation are its leaves; ``MLPConfig`` (filter name,
feature and parameter names, hidden sizes) is static. It is saved and loaded like every
denoiser (``jaxdenoise.save`` / ``jaxdenoise.load``).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.classical import NAMED
from jaxdenoise.denoiser import Denoised, Denoiser
from jaxdenoise.frame import Frame
from jaxdenoise.mlp import features as F
from jaxdenoise.mlp import network

__all__ = ["MLPConfig", "MLP", "new_model", "predict_params", "params_from_features"]


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static description of a model.

    Attributes:
      method: name of the registered filter method whose parameters the network predicts.
      features: names of the input features (``features.ALL_FEATURES``), in input order.
      params: names of the predicted parameters, in output order; other parameters of the
        method stay at ``MLP.defaults``.
      hidden: sizes of the hidden layers.
    """
    method: str
    features: tuple[str, ...]
    params: tuple[str, ...]
    hidden: tuple[int, ...] = (10,)


class MLP(Denoiser):
    """Attributes: weights (network pytree), defaults (every parameter of the filter: the scale
    of the predicted ones, the value of the others), norm_mean/norm_std ((F,) feature
    normalisation), config (static MLPConfig)."""

    description = "Kalantari et al. 2015 MLP predicting per-pixel joint bilateral parameters"
    weights: dict
    defaults: dict
    norm_mean: jax.Array
    norm_std: jax.Array
    config: MLPConfig = eqx.field(static=True)

    @property
    def needs(self) -> tuple[str, ...]:
        bufs = {n.split(".")[0] for n in self.config.features if n != "spp"}
        bufs |= set(_filter_class(self.config.method).needs)
        return tuple(sorted(bufs - {"color"}))

    def parameters(self) -> dict:
        return {}

    def replace(self, **kw) -> "MLP":
        return dataclasses.replace(self, **kw)

    def __call__(self, frame: Frame) -> Denoised:
        """``frame`` filtered with the parameters the network predicts at every pixel."""
        self.check(frame)
        params = predict_params(self, frame)
        return dataclasses.replace(_filter_class(self.config.method)(), **params)(frame)


def _filter_class(name: str):
    if name not in NAMED:
        raise ValueError(f"an MLP drives one of the filters {sorted(NAMED)}, not {name!r}")
    return NAMED[name]


def _n_outputs(params, defaults) -> int:
    return sum(int(np.prod(np.shape(defaults[p]))) or 1 for p in params)


def new_model(key: jax.Array, config: MLPConfig, norm_mean, norm_std,
              defaults: Optional[dict] = None) -> MLP:
    """A freshly initialised model (it predicts the defaults everywhere until trained).

    ``defaults`` default to the filter's own defaults.
    """
    if defaults is None:
        defaults = _filter_class(config.method)().parameters()
    defaults = {k: jnp.asarray(v, jnp.float32) for k, v in defaults.items()}
    missing = [p for p in config.params if p not in defaults]
    if missing:
        raise ValueError(f"method {config.method!r} has no parameter(s) {missing}; "
                         f"it has {sorted(defaults)}")
    weights = network.init(key, len(config.features), _n_outputs(config.params, defaults),
                           config.hidden)
    return MLP(weights, defaults, jnp.asarray(norm_mean, jnp.float32),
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
