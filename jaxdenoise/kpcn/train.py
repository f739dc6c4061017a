"""Training KPCN on procedural scenes (``data.py``): mini-batches of random crops, Adam,
held-out early stopping, checkpoints; deterministic for a seed.

Loss: relMSE (``metrics.relmse``: mean (x - r)^2 / (r^2 + 0.01)) of the *remodulated* colour
(direct + indirect, after the predicted kernels), on the crop's interior (``margin`` pixels in
from each side, where the net and the kernels saw the crop's true neighbourhood less often).
relMSE is the metric the project reports, so the net is trained on what it is judged by.

Optimiser: Adam (Kingma and Ba 2015) through ``jaxdenoise.training`` (the loop the MLP shares;
``--resume`` continues an interrupted run from its checkpoint).

The commands that trained the shipped model ``jaxdenoise/models/kpcn.jdn`` (guided kernels),
with the figures of their runs, are in ``studies/results/kpcn_training.md``; the model file's
meta holds its own command and history (``jaxdenoise.store.read_header``).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import registry
from jaxdenoise.metrics import RELMSE_EPS, relmse
from jaxdenoise.pipeline import remodulate
from jaxdenoise.training import Adam, fit_model, split_batches
from jaxdenoise.training_cli import (add_options, check_scenes, need_data, save_trained,
                                     train_kwargs)
from jaxdenoise.variance import buffer_sets
from jaxdenoise.xla import jit

from . import data, inputs
from . import model as M
from .network import KPCNConfig

__all__ = ["Arrays", "LOSSES", "balanced_loss", "buffer_sets", "crops", "loss", "main", "prepare",
           "train"]

PROG = "python -m jaxdenoise.kpcn.train"


class Arrays(NamedTuple):
    """Stacked per-image arrays: feats (N, H, W, F), images (N, 2, H, W, 3), albedo (N, H, W, 3),
    guides (N, H, W, N_GUIDES), reference (N, H, W, 3) and the sampling weight of each image
    (N,), so that every source of images (our tracer, each other renderer) is drawn equally
    often however many images it has."""
    feats: np.ndarray
    images: np.ndarray
    albedo: np.ndarray
    guides: np.ndarray
    reference: np.ndarray
    weight: np.ndarray


@jit
def _prepare_one(frame):
    images, variances = inputs.split_images(frame)
    return inputs.features(frame, images, variances), images, inputs.guides(frame)


def source(pair: data.Pair) -> str:
    """Where a pair comes from: "tracer" or the folder of another renderer's files."""
    return "tracer" if data.procedural_scene(pair.name) else pair.name.split("/")[0]


BUFFER_SETS = ("all", "plain", "rendered")


def _frames(frame, buffers: str) -> list:
    """The frames a pair trains on: each of its ``buffer_sets`` ("all"), only the one a file of
    colour and AOVs alone gives (no split, estimated variance: "plain"), or the frame as rendered
    ("rendered")."""
    if buffers not in BUFFER_SETS:
        raise ValueError(f"buffers must be one of {BUFFER_SETS}, got {buffers!r}")
    if buffers == "rendered":
        return [frame]
    sets = buffer_sets(frame)
    return sets if buffers == "all" else sets[-1:]


def prepare(pairs: Sequence[data.Pair], buffers: str = "all") -> Arrays:
    """Network inputs of every pair (of the frames ``_frames`` gives for ``buffers``), computed
    on whole images (so crops see true neighbours)."""
    rows, sources = [], []
    for p in pairs:
        frame = p.frame._replace(objectid=None, motion=None)
        for f in _frames(frame, buffers):
            feats, images, guides = _prepare_one(f)
            rows.append((feats, images, f.albedo, guides, p.reference))
            sources.append(source(p))
    counts = {s: sources.count(s) for s in set(sources)}
    weight = np.array([1.0 / (counts[s] * len(counts)) for s in sources])
    return Arrays(*[np.stack([np.asarray(r[k], np.float32) for r in rows]) for k in range(5)],
                  weight)


def crops(arr: Arrays, rng: np.random.Generator, n: int, size: int) -> Arrays:
    """``n`` random size x size crops, each of an image drawn with probability ``arr.weight``."""
    idx = rng.choice(len(arr.feats), n, p=arr.weight / arr.weight.sum())
    h, w = arr.feats.shape[1:3]
    ys, xs = rng.integers(0, h - size + 1, n), rng.integers(0, w - size + 1, n)
    cut = lambda a, i, y, x: a[i, ..., y:y + size, x:x + size, :]
    return Arrays(*[np.stack([cut(a, i, y, x) for i, y, x in zip(idx, ys, xs)])
                    for a in arr[:5]], np.ones(n))


def _interiors(weights, model: M.KPCN, batch: Arrays, margin: int):
    """(denoised, noisy, reference) crops' interiors, (N, h, w, 3) each."""
    out = M.denoise_parts(model.replace(weights=weights), batch.feats, batch.images, batch.albedo,
                          batch.guides)
    inner = (slice(None), slice(margin, out.shape[1] - margin), slice(margin, out.shape[2] - margin))
    noisy = remodulate(batch.images.sum(axis=1), batch.albedo)
    return out[inner], noisy[inner], batch.reference[inner]


def loss(weights, model: M.KPCN, batch: Arrays, margin: int):
    """relMSE of the denoised crops' interiors against their references."""
    out, _, ref = _interiors(weights, model, batch, margin)
    return relmse(out, ref)


BALANCE_FLOOR = 1e-3  # the noisy relMSE below which a crop counts as this noisy (flat, clean areas)


def balanced_loss(weights, model: M.KPCN, batch: Arrays, margin: int):
    """Mean over crops of the denoised crop's relMSE over the noisy crop's (floored at
    ``BALANCE_FLOOR``): the error left as a fraction of the error given. Under plain relMSE the
    1-spp crops, whose errors are a hundred times those at 64 spp, set nearly all of the
    gradient; this weighs every noise level alike."""
    out, noisy, ref = _interiors(weights, model, batch, margin)
    per_crop = lambda x: jnp.mean((x - ref) ** 2 / (ref * ref + RELMSE_EPS), axis=(1, 2, 3))
    return jnp.mean(per_crop(out) / jnp.maximum(per_crop(noisy), BALANCE_FLOOR))


LOSSES = {"relmse": loss, "balanced": balanced_loss}


def norm_stats(arr: Arrays):
    """Per-channel mean and std of the inputs (std floored at 1e-3)."""
    f = arr.feats.reshape(-1, arr.feats.shape[-1]).astype(np.float64)
    return f.mean(0).astype(np.float32), np.maximum(f.std(0), 1e-3).astype(np.float32)


def train(model: M.KPCN, tr: Arrays, va: Arrays, *, steps: int = 100000,
          minutes: float = 60.0, batch: int = 8, size: int = 48, margin: int = 8,
          lr: float = 1e-3, val_crops: int = 64, eval_every: int = 100, patience: int = 10,
          seed: int = 0, checkpoint: str | None = None, resume: bool = False,
          quiet: bool = False, refresh=None, refresh_every: int = 500, devices="local",
          loss_name: str = "relmse"):
    """Train ``model`` with Adam through ``jaxdenoise.training.fit_weights``; returns (model
    with the best held-out weights, History).

    Stops after ``steps`` steps, ``minutes`` of training, or ``patience`` evaluations without a
    better held-out loss (the mean over ``val_crops`` fixed crops of ``va``). ``checkpoint``,
    ``resume``: the run's state after every evaluation, and whether to start from it.
    ``refresh``: an optional () -> Arrays called every ``refresh_every`` batches to take in
    training images rendered meanwhile (a run is deterministic for a seed when the data do
    not change). ``devices``: the devices each batch of crops is split over
    (``training.fit_weights``). ``loss_name``: the loss of ``LOSSES`` trained on and held out."""
    vrng = np.random.default_rng(seed + 1)
    val_b = split_batches(crops(va, vrng, val_crops, size), batch)
    data, drawn = [tr], [0]

    def next_batch(rng):
        drawn[0] += 1
        if refresh is not None and drawn[0] % refresh_every == 0:
            data[0] = refresh()
        return crops(data[0], rng, batch, size)

    weights, hist = fit_model(model, model.weights, LOSSES[loss_name], margin, next_batch, val_b,
                              optimizer=Adam(lr), steps=steps, eval_every=eval_every,
                              patience=patience, minutes=minutes, seed=seed,
                              checkpoint=checkpoint, resume=resume, quiet=quiet,
                              name="train kpcn", devices=devices)
    return model.replace(weights=weights), hist


def _parser():
    p = argparse.ArgumentParser(prog=PROG,
                                description="Train the kernel-predicting CNN on cached "
                                            "procedural-scene renders (python -m "
                                            "jaxdenoise.kpcn.data) and save it as a denoiser file (.jdn).")
    add_options(p, "out scenes val_scenes size ref_spp cache", out="jaxdenoise/models/kpcn.jdn",
                scenes="4-55", size=80, ref_spp=512, cache=data.CACHE)
    p.add_argument("--files", nargs="*", default=[], help="folders of other renderers' files "
                   "to train on too (data.folder_pairs); their scenes proc<N> with N in "
                   "--val-scenes are held out")
    add_options(p, "render")
    p.add_argument("--buffers", choices=BUFFER_SETS, default="all", help="train and hold out "
                   "on every buffer set of each render (all), only on colour and AOVs with an "
                   "estimated variance and no direct/indirect split (plain), or on the renders "
                   "as they are (rendered)")
    p.add_argument("--width", type=int, default=32, help="hidden channels")
    p.add_argument("--unet", default="", help="U-Net predictor with these widths per scale, "
                   "e.g. 16,32,64 (default: the dilated stack of --width channels)")
    p.add_argument("--k", type=int, default=5, help="kernel side")
    p.add_argument("--levels", type=int, default=3, help="a-trous levels of the kernels")
    p.add_argument("--guided", action="store_true", help="guided kernels: the net also "
                   "predicts bandwidths of normal, depth, albedo and luminance terms")
    p.add_argument("--blend", action="store_true", help="the net also predicts per pixel how "
                   "much of the result is filtered demodulated (divided by albedo) and how much "
                   "as rendered (KPCNConfig.blend)")
    p.add_argument("--outlier-clamp", type=float, default=None, help="clamp fireflies of the "
                   "frames the model denoises to K times their 7x7 mean (KPCNConfig."
                   "outlier_clamp; inference only: training sees the frames as rendered; "
                   "default: off, or the --init model's)")
    p.add_argument("--loss", choices=sorted(LOSSES), default="relmse", help="relmse: the "
                   "crops' relMSE; balanced: each crop's relMSE over its noisy input's, so "
                   "that every noise level weighs alike")
    add_options(p, "steps minutes batch crop margin lr eval_every patience")
    p.add_argument("--refresh-every", type=int, default=0, help="re-read the cache every N "
                   "steps to train on scenes rendered meanwhile (0: never)")
    add_options(p, "resume init devices seed quiet", helps={"init": "continue from this model "
                "file (its configuration and normalisation; Adam restarts; with --guided an "
                "unguided model gains bandwidth outputs, with --blend a model without it the "
                "blend output)"})
    return p


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    kw = dict(size=a.size, ref_spp=a.ref_spp, cache_dir=a.cache, quiet=a.quiet)

    def file_pairs():
        """(training, held-out) pairs of the --files folders."""
        return data.held_out_split(a.files, data.parse_range(a.val_scenes), quiet=True)

    def training_pairs(render: bool, files: list):
        return data.load_pairs(data.parse_range(a.scenes), render=render, **kw) + files

    files_tr, files_va = file_pairs()
    tr_pairs = training_pairs(a.render, files_tr)
    check_scenes(data.parse_range(a.scenes), tr_pairs, a.cache, "jaxdenoise.kpcn.data")
    va_pairs = data.load_pairs(data.parse_range(a.val_scenes), render=a.render, **kw) + files_va
    need_data(tr_pairs, va_pairs, "pairs", a.cache, "jaxdenoise.kpcn.data")
    tr, va = prepare(tr_pairs, a.buffers), prepare(va_pairs, a.buffers)
    refresh = None
    if a.refresh_every:
        refresh = lambda: prepare(training_pairs(False, file_pairs()[0]), a.buffers)
    unet = tuple(int(c) for c in a.unet.split(",")) if a.unet else ()
    cfg = KPCNConfig(inputs.N_FEATURES, a.width, k=a.k, levels=a.levels, guided=a.guided,
                     unet=unet, blend=a.blend)
    model = M.new_model(jax.random.PRNGKey(a.seed), cfg, *norm_stats(tr))
    if a.init:
        model = registry.load_file(a.init)[0]
        if a.guided:
            model = M.with_guides(model)
        if a.blend:
            model = M.with_blend(model)
    if a.outlier_clamp is not None:
        model = model.replace(config=dataclasses.replace(model.config,
                                                         outlier_clamp=a.outlier_clamp))
    model, hist = train(model, tr, va, refresh=refresh, refresh_every=a.refresh_every or 1,
                        loss_name=a.loss, **train_kwargs(a))
    if refresh is not None:
        tr_pairs = training_pairs(False, file_pairs()[0])
    scenes = sorted({p.name.rsplit("/", 1)[0] for p in tr_pairs})
    save_trained(a.out, model, hist, prog=PROG, argv=argv, data={
        "train_scenes": len(scenes), "train_pairs": len(tr_pairs),
        "train_sources": sorted({source(p) for p in tr_pairs}),
        "val_pairs": len(va_pairs), "size": a.size, "ref_spp": a.ref_spp})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
