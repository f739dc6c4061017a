"""Training the layer-embedding denoiser on per-sample renders of procedural scenes
(``data.py``): mini-batches of random crops, Adam, held-out early stopping, checkpoints;
deterministic for a seed.

Loss: relMSE (``metrics.relmse``: mean (x - r)^2 / (r^2 + 0.01)) of the remodulated colour on
the crop's interior (``margin`` pixels in from each side), as ``kpcn.train``. A batch holds
crops of one spp (the sample count is part of the arrays' shape: one compilation per spp);
each step draws its spp, then its crops, from the run's generator.

Optimiser: Adam through ``jaxdenoise.training.fit_weights`` (the loop the MLP and KPCN share;
``--resume`` continues an interrupted run from its checkpoint ``OUT.ckpt.jdn`` to the same
result).

The commands of the design runs and of the shipped model ``jaxdenoise/models/
layer_embedding.jdn``, with their figures, are in ``studies/results/
layer_embedding_training.md``; the model file's meta holds its own command and history.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from .. import registry
from ..frame import Frame
from ..kpcn.data import Pair, parse_range
from ..metrics import relmse
from ..training import Adam, fit_model, split_batches
from ..training_cli import add_options, check_scenes, need_data, save_trained, train_kwargs
from . import data
from . import model as M

__all__ = ["Arrays", "crops", "loss", "main", "prepare", "train"]

PROG = "python -m jaxdenoise.layer_embedding.train"


class Arrays(NamedTuple):
    """Stacked images of one spp: samples (N, H, W, S, 19), albedo (N, H, W, 3), reference
    (N, H, W, 3)."""
    samples: np.ndarray
    albedo: np.ndarray
    reference: np.ndarray


def prepare(pairs: Sequence[Pair]) -> dict[int, Arrays]:
    """spp -> the stacked arrays of every pair of that spp."""
    out = {}
    for spp in sorted({p.spp for p in pairs}):
        group = [p for p in pairs if p.spp == spp]
        out[spp] = Arrays(np.stack([np.asarray(p.frame.samples, np.float32) for p in group]),
                          np.stack([np.asarray(p.frame.albedo, np.float32) for p in group]),
                          np.stack([np.asarray(p.reference, np.float32) for p in group]))
    return out


def crops(arr: Arrays, rng: np.random.Generator, n: int, size: int) -> Arrays:
    """``n`` random size x size crops of images drawn uniformly from ``arr``."""
    idx = rng.integers(0, len(arr.samples), n)
    h, w = arr.samples.shape[1:3]
    ys, xs = rng.integers(0, h - size + 1, n), rng.integers(0, w - size + 1, n)
    return Arrays(*[np.stack([a[i, y:y + size, x:x + size] for i, y, x in zip(idx, ys, xs)])
                    for a in arr])


def weights_of(model: M.LayerEmbedding) -> dict:
    """The trained arrays of ``model``, as one pytree."""
    return {"mlp": model.mlp, "split": model.split, "kernels": model.kernels}


def with_weights(model: M.LayerEmbedding, weights: dict) -> M.LayerEmbedding:
    return dataclasses.replace(model, **weights)


def denoise_batch(model: M.LayerEmbedding, samples, albedo):
    """(B, H, W, 3) denoised colours of a batch of crops (samples (B, H, W, S, 19), albedo)."""
    def one(s, a):
        color = s[..., :3].mean(axis=2)
        return model(Frame(color=color, albedo=a, samples=s)).color
    return jax.vmap(one)(samples, albedo)


def loss(weights, model: M.LayerEmbedding, batch: Arrays, margin: int):
    """relMSE of the denoised crops' interiors against their references."""
    out = denoise_batch(with_weights(model, weights), batch.samples, batch.albedo)
    inner = (slice(None), slice(margin, out.shape[1] - margin), slice(margin, out.shape[2] - margin))
    return relmse(out[inner], batch.reference[inner])


def train(model: M.LayerEmbedding, tr: dict[int, Arrays], va: dict[int, Arrays], *,
          steps: int = 100000, minutes: float = 60.0, batch: int = 8, size: int = 48,
          margin: int = 8, lr: float = 1e-3, val_crops: int = 16, eval_every: int = 100,
          patience: int = 10, seed: int = 0, checkpoint: str | None = None,
          resume: bool = False, quiet: bool = False, devices="local"):
    """Train ``model`` with Adam through ``jaxdenoise.training.fit_weights``; returns (model
    with the best held-out weights, History).

    Stops after ``steps`` steps, ``minutes`` of training, or ``patience`` evaluations without a
    better held-out loss (the mean over ``val_crops`` fixed crops of ``va`` per spp).
    ``checkpoint``, ``resume``: the run's state after every evaluation, and whether to start
    from it."""
    vrng = np.random.default_rng(seed + 1)
    val_b = [b for spp in sorted(va)
             for b in split_batches(crops(va[spp], vrng, val_crops, size), batch)]
    spps = sorted(tr)

    def next_batch(rng):
        spp = spps[rng.integers(len(spps))]
        return crops(tr[spp], rng, batch, size)

    weights, hist = fit_model(model, weights_of(model), loss, margin, next_batch, val_b,
                              optimizer=Adam(lr), steps=steps, eval_every=eval_every,
                              patience=patience, minutes=minutes, seed=seed,
                              checkpoint=checkpoint, resume=resume, quiet=quiet,
                              name="train layer_embedding", devices=devices)
    return with_weights(model, weights), hist


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(c) for c in text.split(",") if c)


def _parser():
    p = argparse.ArgumentParser(prog=PROG,
                                description="Train the layer-embedding denoiser on cached "
                                            "per-sample renders of procedural scenes (python -m "
                                            "jaxdenoise.layer_embedding.data) and save it as a "
                                            "denoiser file (.jdn).")
    add_options(p, "out scenes val_scenes", out="jaxdenoise/models/layer_embedding.jdn",
                scenes="4-55")
    p.add_argument("--spp", default="2,4,8", help="spps of the noisy renders")
    add_options(p, "size ref_spp cache render", size=64, ref_spp=512, cache=data.CACHE)
    p.add_argument("--layers", type=int, default=M.LAYERS, help="K, layers per pixel")
    p.add_argument("--embedding", type=int, default=16, help="values per sample embedding")
    p.add_argument("--hidden", default="32,32", help="hidden widths of the per-sample MLP")
    p.add_argument("--unet", default="16,32,64", help="kernel predictor's U-Net widths")
    p.add_argument("--k", type=int, default=5, help="kernel side")
    p.add_argument("--levels", type=int, default=3, help="a-trous levels of the kernels")
    add_options(p, "steps minutes batch crop margin lr eval_every patience resume init devices "
                "seed quiet", helps={"init": "continue from this model file (its configuration "
                                             "and weights; Adam restarts; the size options are "
                                             "ignored)"})
    return p


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    kw = dict(size=a.size, ref_spp=a.ref_spp, spps=_ints(a.spp), cache_dir=a.cache,
              render=a.render, quiet=a.quiet)
    tr_pairs = data.load_pairs(parse_range(a.scenes), **kw)
    check_scenes(parse_range(a.scenes), tr_pairs, a.cache, "jaxdenoise.layer_embedding.data")
    va_pairs = data.load_pairs(parse_range(a.val_scenes), **kw)
    need_data(tr_pairs, va_pairs, "pairs", a.cache, "jaxdenoise.layer_embedding.data")
    cfg = M.layer_config(a.layers, a.embedding, _ints(a.hidden), _ints(a.unet), a.k, a.levels)
    model = M.new_model(a.seed, cfg)
    if a.init:
        model = registry.load_file(a.init)[0]
        if not isinstance(model, M.LayerEmbedding):
            raise SystemExit(f"{a.init} holds a {type(model).__name__}, not a LayerEmbedding")
    model, hist = train(model, prepare(tr_pairs), prepare(va_pairs), **train_kwargs(a))
    scenes = sorted({p.name.rsplit("/", 1)[0] for p in tr_pairs})
    n_weights = sum(int(np.size(x)) for x in jax.tree.leaves(weights_of(model)))
    save_trained(a.out, model, hist, prog=PROG, argv=argv, data={
        "train_scenes": len(scenes), "train_pairs": len(tr_pairs),
        "val_pairs": len(va_pairs), "size": a.size, "ref_spp": a.ref_spp,
        "spps": list(_ints(a.spp)), "weights": n_weights, "layers": model.config.layers,
        "embedding": model.config.embedding, "kernel": model.config.kernels.k})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
