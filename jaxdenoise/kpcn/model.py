"""A trained KPCN: weights, input normalisation and configuration; denoising a Frame; the
versioned ``.npz`` file format (``jaxdenoise/models/kpcn.npz`` ships with the package)."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.frame import Frame
from jaxdenoise.pipeline import remodulate

from . import inputs, network
from .network import KPCNConfig

__all__ = ["KPCNModel", "ModelFormatError", "FORMAT", "VERSION", "new_model", "with_guides",
           "denoise_parts", "denoise", "save", "load"]

FORMAT = "jaxdenoise.kpcn"
VERSION = 1


class ModelFormatError(ValueError):
    """A file that is not a jaxdenoise KPCN model, or of an unsupported version."""


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KPCNModel:
    """weights (network pytree), norm_mean / norm_std ((F,) input normalisation), config."""
    weights: dict
    norm_mean: jax.Array
    norm_std: jax.Array
    config: KPCNConfig = dataclasses.field(metadata=dict(static=True))

    def replace(self, **kw) -> "KPCNModel":
        return dataclasses.replace(self, **kw)


def new_model(key, config: KPCNConfig, norm_mean=None, norm_std=None) -> KPCNModel:
    n = config.n_in
    mean = jnp.zeros(n) if norm_mean is None else jnp.asarray(norm_mean, jnp.float32)
    std = jnp.ones(n) if norm_std is None else jnp.asarray(norm_std, jnp.float32)
    return KPCNModel(network.init(key, config), mean, std, config)


def with_guides(model: KPCNModel) -> KPCNModel:
    """The guided version of an unguided ``model`` (to warm-start training): the same net
    and logits, bandwidth outputs with zero weights and their initial bias."""
    cfg = model.config
    if cfg.guided:
        return model
    new = dataclasses.replace(cfg, guided=True)
    fresh = network.init(jax.random.PRNGKey(0), new)
    n, kk = len(cfg.dilations), cfg.k * cfg.k
    shape = (2, cfg.levels)
    w_old = model.weights[f"w{n}"].reshape(cfg.width, *shape, kk)
    b_old = model.weights[f"b{n}"].reshape(*shape, kk)
    w_new = fresh[f"w{n}"].reshape(cfg.width, *shape, new.per_level)
    b_new = fresh[f"b{n}"].reshape(*shape, new.per_level)
    w_new = w_new.at[..., :kk].set(w_old).at[..., kk:].set(0.0)
    weights = dict(model.weights, **{f"w{n}": w_new.reshape(1, 1, cfg.width, new.n_out),
                                     f"b{n}": b_new.at[..., :kk].set(b_old).reshape(-1)})
    return model.replace(weights=weights, config=new)


def denoise_parts(model: KPCNModel, feats, images, albedo, custom_grad: bool = True):
    """Batched core: feats (B, H, W, F) raw inputs, images (B, 2, H, W, 3) demodulated direct /
    indirect, albedo (B, H, W, 3) -> (B, H, W, 3) remodulated colour, direct + indirect."""
    x = (feats - model.norm_mean) / model.norm_std
    raw = network.forward(model.weights, x, model.config)
    filt = jax.vmap(lambda im, r, f: network.filter_images(im, r, model.config, custom_grad,
                                                           inputs.guides(f)))(images, raw, feats)
    return jax.vmap(remodulate)(filt.sum(axis=1), albedo)


def denoise(model: KPCNModel, frame: Frame) -> jax.Array:
    """(H, W, 3) denoised colour of ``frame`` (needs albedo, normal, depth)."""
    frame.require("albedo", "normal", "depth")
    images, variances = inputs.split_images(frame)
    feats = inputs.features(frame, images, variances)
    return denoise_parts(model, feats[None], images[None], jnp.asarray(frame.albedo)[None])[0]


def save(path, model: KPCNModel, meta: Optional[dict] = None) -> None:
    """Write ``model`` and a JSON-able ``meta`` dict (training settings, scores) to ``path``."""
    header = {"format": FORMAT, "version": VERSION, "config": dataclasses.asdict(model.config),
              "meta": meta or {}}
    arrays = {f"weights/{k}": np.asarray(v, np.float32) for k, v in model.weights.items()}
    tmp = f"{os.fspath(path)}.tmp.npz"
    os.makedirs(os.path.dirname(os.path.abspath(tmp)), exist_ok=True)
    np.savez_compressed(tmp, header=np.array(json.dumps(header)),
                        norm_mean=np.asarray(model.norm_mean), norm_std=np.asarray(model.norm_std),
                        **arrays)
    os.replace(tmp, path)  # never leave a half-written model behind


def load(path) -> tuple[KPCNModel, dict]:
    """Read a model written by ``save``; returns (model, meta)."""
    try:
        z = np.load(path, allow_pickle=False)
        header = json.loads(str(z["header"]))
    except (OSError, KeyError, ValueError) as e:
        raise ModelFormatError(f"{path}: not a jaxdenoise KPCN model ({e})") from e
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise ModelFormatError(f"{path}: format {header.get('format')!r} version "
                               f"{header.get('version')}, expected {FORMAT!r} version {VERSION}")
    c = header["config"]
    config = KPCNConfig(c["n_in"], c["width"], tuple(c["dilations"]), c["k"], c["levels"],
                        c.get("guided", False))
    weights = {k.split("/", 1)[1]: jnp.asarray(z[k]) for k in z.files if k.startswith("weights/")}
    return KPCNModel(weights, jnp.asarray(z["norm_mean"]), jnp.asarray(z["norm_std"]),
                     config), header["meta"]
