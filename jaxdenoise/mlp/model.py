"""A trained per-pixel parameter predictor: network weights, the features it reads, their
normalisation and the filter it drives; prediction, denoising and the versioned ``.npz`` format.

``MLPModel`` is a pytree: weights, default parameters and normalisation are its data, the
``MLPConfig`` (method name, feature and parameter names, hidden sizes) is static.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.frame import Frame
from jaxdenoise.mlp import features as F
from jaxdenoise.mlp import network

__all__ = ["MLPConfig", "MLPModel", "ModelFormatError", "FORMAT", "VERSION", "new_model",
           "predict_params", "denoise", "save", "load", "read_config"]

FORMAT = "jaxdenoise.mlp"
VERSION = 1


class ModelFormatError(ValueError):
    """A model file that is not a jaxdenoise MLP model, or of an unsupported version."""


@dataclasses.dataclass(frozen=True)
class MLPConfig:
    """Static description of a model.

    Attributes:
      method: name of the registered filter method whose parameters the network predicts.
      features: names of the input features (``features.ALL_FEATURES``), in input order.
      params: names of the predicted parameters, in output order; other parameters of the
        method stay at ``MLPModel.defaults``.
      hidden: sizes of the hidden layers.
    """
    method: str
    features: tuple[str, ...]
    params: tuple[str, ...]
    hidden: tuple[int, ...] = (10,)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MLPModel:
    """Attributes: weights (network pytree), defaults (every parameter of the method: the scale
    of the predicted ones, the value of the others), norm_mean/norm_std ((F,) feature
    normalisation), config (static MLPConfig)."""
    weights: dict
    defaults: dict
    norm_mean: jax.Array
    norm_std: jax.Array
    config: MLPConfig = dataclasses.field(metadata=dict(static=True))

    def replace(self, **kw) -> "MLPModel":
        return dataclasses.replace(self, **kw)


def _method(name: str):
    from jaxdenoise.methods import get_method
    return get_method(name)


def _n_outputs(params, defaults) -> int:
    return sum(int(np.prod(np.shape(defaults[p]))) or 1 for p in params)


def new_model(key: jax.Array, config: MLPConfig, norm_mean, norm_std,
              defaults: Optional[dict] = None) -> MLPModel:
    """A freshly initialised model (it predicts the defaults everywhere until trained).

    ``defaults`` default to the method's ``default_params()``.
    """
    if defaults is None:
        defaults = _method(config.method).default_params()
    defaults = {k: jnp.asarray(v, jnp.float32) for k, v in defaults.items()}
    missing = [p for p in config.params if p not in defaults]
    if missing:
        raise ValueError(f"method {config.method!r} has no parameter(s) {missing}; "
                         f"it has {sorted(defaults)}")
    weights = network.init(key, len(config.features), _n_outputs(config.params, defaults),
                           config.hidden)
    return MLPModel(weights, defaults, jnp.asarray(norm_mean, jnp.float32),
                    jnp.asarray(norm_std, jnp.float32), config)


def params_from_features(model: MLPModel, raw_features: jax.Array) -> dict:
    """The method's parameters, predicted ones as (H, W) / (L, H, W) maps, from (H, W, F) raw
    features (Kalantari et al. 2015, Eq. 5: the network evaluated per pixel)."""
    x = F.normalise(raw_features, model.norm_mean, model.norm_std)
    z = network.forward(model.weights, x)
    pred = network.to_params(z, model.config.params, model.defaults)
    return {**model.defaults, **pred}


def predict_params(model: MLPModel, frame: Frame, spp: Optional[float] = None) -> dict:
    """The method's parameters predicted for ``frame`` (FrameError if it lacks a feature)."""
    return params_from_features(model, F.compute_features(frame, model.config.features, spp))


def denoise(model: MLPModel, frame: Frame, spp: Optional[float] = None) -> jax.Array:
    """(H, W, 3) ``frame`` filtered by the model's method with its predicted parameters."""
    return _method(model.config.method).apply(frame, predict_params(model, frame, spp))


def save(path, model: MLPModel, meta: Optional[dict] = None) -> None:
    """Write ``model`` (and a JSON-able ``meta`` dict: training settings, scores) to ``path``."""
    cfg = dataclasses.asdict(model.config)
    arrays = {f"weights/{k}": np.asarray(v) for k, v in model.weights.items()}
    arrays.update({f"defaults/{k}": np.asarray(v) for k, v in model.defaults.items()})
    header = {"format": FORMAT, "version": VERSION, "config": cfg, "meta": meta or {}}
    tmp = f"{os.fspath(path)}.tmp.npz"
    os.makedirs(os.path.dirname(os.path.abspath(tmp)), exist_ok=True)
    np.savez(tmp, header=np.array(json.dumps(header)), norm_mean=np.asarray(model.norm_mean),
             norm_std=np.asarray(model.norm_std), **arrays)
    os.replace(tmp, path)  # never leave a half-written model behind


def _open(path):
    """(npz, header) of a model file, checking its format and version."""
    try:
        z = np.load(path, allow_pickle=False)
        header = json.loads(str(z["header"]))
    except (OSError, KeyError, ValueError) as e:
        raise ModelFormatError(f"{path}: not a jaxdenoise MLP model ({e})") from e
    if header.get("format") != FORMAT:
        raise ModelFormatError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    if header.get("version") != VERSION:
        raise ModelFormatError(f"{path}: model version {header.get('version')}, this "
                               f"jaxdenoise reads version {VERSION}")
    c = header["config"]
    return z, header, MLPConfig(c["method"], tuple(c["features"]), tuple(c["params"]),
                                tuple(c["hidden"]))


def read_config(path) -> MLPConfig:
    """The static configuration of a model file, without loading its weights."""
    return _open(path)[2]


def load(path) -> tuple[MLPModel, dict]:
    """Read a model written by ``save``; returns (model, meta)."""
    z, header, config = _open(path)
    group = lambda g: {k.split("/", 1)[1]: jnp.asarray(z[k]) for k in z.files
                       if k.startswith(g + "/")}
    model = MLPModel(group("weights"), group("defaults"), jnp.asarray(z["norm_mean"]),
                     jnp.asarray(z["norm_std"]), config)
    return model, header["meta"]
