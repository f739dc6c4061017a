"""Training the recurrent denoising autoencoder on procedural sequences (``data.py``): batches
of random space-time crops, Adam, held-out early stopping, checkpoints and resume through
``jaxdenoise.training.fit_weights``; deterministic for a seed.

Loss (Chaitanya et al. 2017, Sec. 5.2): L = 0.8 L_s + 0.1 L_g + 0.1 L_t, each a weighted sum
over the frames of a crop with weights rising towards its last frame (``frame_weights``: the
early frames, with little history, count less), on the interior ``margin`` pixels in:

    L_s = mean |T(x_t) - T(r_t)|                               spatial L1
    L_g = mean |LoG * T(x_t) - LoG * T(r_t)|                   high-frequency error (HFEN)
    L_t = mean |(T(x_t) - T(x_{t-1})) - (T(r_t) - T(r_{t-1}))|   temporal L1
    L_r = mean (x_t - r_t)^2 / (r_t^2 + 0.01)                  relMSE (``metrics.relmse``)

x: the denoised colour, r: the reference, LoG a 5 x 5 Laplacian of Gaussian (sigma 1), and
T(v) = log(1 + v / 0.1). T is the "relMSE-friendly" space: its slope 1 / (v + 0.1) is, within
a factor sqrt 2, the 1 / sqrt(r^2 + 0.01) that weighs an error in the project's relMSE, so an
L1 in T is relative for bright pixels and absolute for dark ones as relMSE is, while its
logarithm keeps fireflies from dominating a batch. That also keeps a few pixels far off (a
light's pixels pulled into its neighbours) from counting much, which relMSE, squared, counts
fully: ``--relmse-weight`` adds L_r itself.

    nice -n 10 python -m jaxdenoise.rae.train --minutes 45

writes ``jaxdenoise/models/rae.jdn`` (and ``rae.ckpt.jdn`` after every evaluation; ``--resume``
continues from it). The file's meta holds the command and the history.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import registry
from jaxdenoise.metrics import relmse
from jaxdenoise.training import Adam, fit_model, split_batches
from jaxdenoise.training_cli import (add_options, check_scenes, need_data, save_trained,
                                     train_kwargs)
from jaxdenoise.xla import jit

from ..kpcn.data import parse_range
from . import data, network
from . import model as M
from .network import RAEConfig

__all__ = ["Arrays", "prepare", "crops", "matching_weights", "frame_weights", "log_space",
           "log_kernel", "light_scale", "sequence_loss", "loss", "train", "main"]

PROG = "python -m jaxdenoise.rae.train"

WEIGHTS = (0.8, 0.1, 0.1, 0.0)   # L_s, L_g, L_t (Sec. 5.2), L_r
KNEE = 0.1                  # T(v) = log(1 + v / KNEE)


class Arrays(NamedTuple):
    """Stacked clips: x (N, T, H, W, N_IN) inputs, albedo (N, T, H, W, 3), reference
    (N, T, H, W, 3); for a model with ``RAEConfig.history`` also geometry (N, T, H, W,
    ``model.GEOMETRY``) and motion (N, T, H, W, 2)."""
    x: np.ndarray
    albedo: np.ndarray
    reference: np.ndarray
    geometry: np.ndarray | None = None
    motion: np.ndarray | None = None


@jit
def _features(color, albedo, normal, depth, roughness):
    return network.features(color, albedo, normal, depth, roughness)


def prepare(clips: Sequence[data.Clip]) -> Arrays:
    """Network inputs of every clip (all the same shape)."""
    def stack(c, field):
        return np.stack([np.asarray(getattr(f, field), np.float32) for f in c.frames])

    def motion(c):
        return np.stack([np.zeros(f.color.shape[:2] + (2,), np.float32) if f.motion is None
                         else np.asarray(f.motion, np.float32) for f in c.frames])

    def geom(c):
        oid = None if c.frames[0].objectid is None else stack(c, "objectid")
        return np.asarray(M.geometry(stack(c, "depth"), stack(c, "normal"), oid))

    xs = [np.asarray(_features(*(stack(c, k) for k in ("color", "albedo", "normal", "depth",
                                                        "roughness")))) for c in clips]
    return Arrays(np.stack(xs), np.stack([stack(c, "albedo") for c in clips]),
                  np.stack([c.reference for c in clips]).astype(np.float32),
                  np.stack([geom(c) for c in clips]), np.stack([motion(c) for c in clips]))


def crops(arr: Arrays, rng: np.random.Generator, n: int, frames: int, size: int,
          tint: float = 0.0, exposure: float = 0.0) -> Arrays:
    """``n`` random crops of ``frames`` consecutive frames and size x size pixels, each of a
    clip drawn uniformly, its light scaled by ``light_scale`` (per channel exp(U(-tint, tint))
    times exp(U(-exposure, exposure))): the same render of the scene with every emitter's
    radiance so tinted, since light transport is linear in the emission."""
    idx = rng.integers(0, len(arr.x), n)
    t_all, h, w = arr.x.shape[1:4]
    ts = rng.integers(0, t_all - frames + 1, n)
    ys, xs = rng.integers(0, h - size + 1, n), rng.integers(0, w - size + 1, n)
    cut = lambda a, i, t, y, x: a[i, t:t + frames, y:y + size, x:x + size]  # noqa: E731
    out = Arrays(*[None if a is None else np.stack([cut(a, *k) for k in zip(idx, ts, ys, xs)])
                   for a in arr])
    if tint or exposure:
        k = np.exp(rng.uniform(-tint, tint, (n, 3)) + rng.uniform(-exposure, exposure, (n, 1)))
        out = light_scale(out, k.astype(np.float32))
    return out


def light_scale(batch: Arrays, k: np.ndarray) -> Arrays:
    """``batch`` with its light (the noisy illumination inside the inputs, and the reference)
    multiplied by k (N, 3) per crop and channel."""
    k5 = k[:, None, None, None, :]
    illum = np.log1p(k5 * np.expm1(batch.x[..., :3]))
    return batch._replace(x=np.concatenate([illum, batch.x[..., 3:]], -1).astype(np.float32),
                          reference=(batch.reference * k5).astype(np.float32))


def frame_weights(t: int) -> jnp.ndarray:
    """(t,) weights of a crop's frames, rising as a Gaussian towards the last one (sigma t / 3)
    and summing to 1."""
    k = jnp.arange(t, dtype=jnp.float32)
    w = jnp.exp(-0.5 * ((k - (t - 1)) / max(t / 3.0, 1e-6)) ** 2)
    return w / w.sum()


def log_space(v):
    """T(v) = log(1 + v / KNEE) of non-negative colour (module note)."""
    return jnp.log1p(jnp.maximum(v, 0.0) / KNEE)


def log_kernel(sigma: float = 1.0, radius: int = 2) -> jnp.ndarray:
    """(2 r + 1, 2 r + 1) Laplacian of Gaussian, zero-sum."""
    k = np.arange(-radius, radius + 1, dtype=np.float64)
    r2 = k[:, None] ** 2 + k[None] ** 2
    g = (r2 - 2 * sigma ** 2) / sigma ** 4 * np.exp(-r2 / (2 * sigma ** 2))
    return jnp.asarray(g - g.mean(), jnp.float32)


def _log_filter(v):
    """(N, T, H, W, C) -> (N, T, H - 4, W - 4, C): every channel convolved with ``log_kernel``."""
    n, t, h, w, c = v.shape
    flat = jnp.moveaxis(v, -1, 2).reshape(n * t * c, h, w, 1)
    k = log_kernel()[:, :, None, None]
    out = jax.lax.conv_general_dilated(flat, k, (1, 1), "VALID",
                                       dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jnp.moveaxis(out.reshape(n, t, c, h - 4, w - 4), 2, -1)


def sequence_loss(out, ref, margin: int = 0, weights=WEIGHTS):
    """The module note's L for (N, T, H, W, 3) output and reference; returns (L, (L_s, L_g,
    L_t, L_r))."""
    inner = (Ellipsis, slice(margin, out.shape[2] - margin), slice(margin, out.shape[3] - margin),
             slice(None))
    a, b = log_space(out[inner]), log_space(ref[inner])
    t = out.shape[1]
    wt = frame_weights(t)
    per_frame = lambda e: jnp.mean(e, axis=(0, 2, 3, 4))  # noqa: E731
    l_s = jnp.sum(wt * per_frame(jnp.abs(a - b)))
    l_g = jnp.sum(wt * per_frame(jnp.abs(_log_filter(a) - _log_filter(b))))
    if t > 1:
        d = jnp.abs(jnp.diff(a, axis=1) - jnp.diff(b, axis=1))
        w1 = wt[1:] / wt[1:].sum()
        l_t = jnp.sum(w1 * per_frame(d))
    else:
        l_t = jnp.zeros(())
    l_r = jnp.sum(wt * jax.vmap(relmse, in_axes=1)(out[inner], ref[inner]))
    ws, wg, wtm, wr = weights
    return ws * l_s + wg * l_g + wtm * l_t + wr * l_r, (l_s, l_g, l_t, l_r)


def loss(weights, model: M.RAE, batch: Arrays, margin: int, relmse_weight: float = 0.0):
    """``sequence_loss`` of the denoised crops against their references, with L_r weighted by
    ``relmse_weight``."""
    extra = (batch.geometry, batch.motion) if model.config.history else ()
    out = M.denoise_sequence(weights, model.config, batch.x, batch.albedo, *extra)
    return sequence_loss(out, batch.reference, margin, WEIGHTS[:3] + (relmse_weight,))[0]


def matching_weights(new: dict, start: dict) -> dict:
    """``new`` with each entry that ``start`` has in the same shapes replaced by ``start``'s,
    and each convolution that reads more input channels than ``start``'s (the same otherwise)
    given ``start``'s weights for its first channels and zeros for the others, so that new
    inputs start ignored."""
    def shapes(t):
        return [a.shape for a in jax.tree.leaves(t)]

    def take(v, s):
        if jax.tree.structure(v) != jax.tree.structure(s):
            return v
        if shapes(v) == shapes(s):
            return s
        (w, b), (ws, bs) = v, s
        if (w.ndim == 4 and b.shape == bs.shape and w.shape[:2] == ws.shape[:2]
                and w.shape[3] == ws.shape[3] and w.shape[2] > ws.shape[2]):
            return jnp.zeros_like(w).at[:, :, :ws.shape[2]].set(ws), bs
        return v

    return {k: take(v, start[k]) if k in start else v for k, v in new.items()}


def train(model: M.RAE, tr: Arrays, va: Arrays, *, steps: int = 100000, minutes: float = 50.0,
          batch: int = 2, frames: int = 8, size: int = 32, margin: int = 4, lr: float = 1e-3,
          eval_every: int = 200, patience: int = 10, seed: int = 0, tint: float = 0.0,
          exposure: float = 0.0, relmse_weight: float = 0.0, checkpoint: str | None = None,
          resume: bool = False, quiet: bool = False):
    """Train ``model`` with Adam through ``training.fit_weights``; returns (model with the
    best held-out weights, History). The held-out loss is ``loss`` on the whole held-out clips
    (every frame, every pixel bar the margin), in batches of ``batch``; ``tint``,
    ``exposure``: the training crops' light scaling (``crops``); ``relmse_weight``: of L_r in
    the loss (the held-out loss too)."""
    def next_batch(rng):
        return crops(tr, rng, batch, frames, size, tint, exposure)

    def weighted_loss(w, m, b, mg):
        return loss(w, m, b, mg, relmse_weight)

    weights, hist = fit_model(model, model.weights, weighted_loss, margin, next_batch,
                              split_batches(va, batch), optimizer=Adam(lr), steps=steps,
                              eval_every=eval_every, patience=patience, minutes=minutes,
                              seed=seed, checkpoint=checkpoint, resume=resume, quiet=quiet,
                              name="train rae", devices=None)
    return model.replace(weights=weights), hist


def _parser():
    p = argparse.ArgumentParser(prog=PROG,
                                description="Train the recurrent denoising autoencoder on cached "
                                            "procedural sequences (python -m jaxdenoise.rae.data) "
                                            "and save it as a denoiser file (.jdn).")
    add_options(p, "out scenes val_scenes", out="jaxdenoise/models/rae.jdn", scenes="4-39")
    p.add_argument("--frames-cached", type=int, default=12, help="frames per cached sequence")
    add_options(p, "size ref_spp cache render", size=64, ref_spp=128, cache=data.CACHE,
                helps={"render": "render missing scenes"})
    p.add_argument("--widths", default="12,16,24,32", help="channels per encoder level")
    p.add_argument("--kernels", type=int, default=0, help="levels of predicted 5x5 kernels "
                   "(0: the direct output of Chaitanya et al.)")
    p.add_argument("--history", action="store_true", help="accumulate the noisy illumination "
                   "along the motion vectors, with a learnt blend, before the kernels filter it "
                   "(RAEConfig.history)")
    p.add_argument("--guided", action="store_true", help="guide the kernels by normal, depth "
                   "and luminance with predicted bandwidths (RAEConfig.guided; needs --kernels "
                   "and --history)")
    p.add_argument("--outlier-clamp", type=float, default=0.0, help="clamp each frame's "
                   "fireflies to K times their ring's mean first (RAEConfig.outlier_clamp; 0: "
                   "off)")
    p.add_argument("--history-clamp", type=int, default=0, help="bound the warped history by "
                   "the same-surface maximum of this frame's noisy illumination over a window "
                   "of this radius (RAEConfig.history_clamp; 0: off)")
    p.add_argument("--guide-floor", type=float, default=0.0, help="least bandwidth of every "
                   "guide term (RAEConfig.guide_floor)")
    p.add_argument("--init-weights", default="", help="a model file whose weights of the same "
                   "name and shape start this run (the others start as new; a first layer "
                   "with more inputs keeps its weights for the old ones); the model of "
                   "--widths, --kernels, --history, --guided and the clamps")
    add_options(p, "steps minutes batch", minutes=45.0, batch=2)
    p.add_argument("--frames", type=int, default=8, help="frames per crop")
    add_options(p, "crop margin lr eval_every patience", crop=32, margin=4, eval_every=200,
                helps={"crop": "crop side (a multiple of 8)"})
    p.add_argument("--tint", type=float, default=0.6, help="per-channel light scaling of the "
                   "training crops: exp(U(-T, T)) (0: off)")
    p.add_argument("--exposure", type=float, default=1.0, help="overall light scaling of the "
                   "training crops: exp(U(-E, E)) (0: off)")
    p.add_argument("--relmse-weight", type=float, default=0.0, help="weight of the relMSE "
                   "term L_r in the loss (module note; 0: the paper's loss)")
    add_options(p, "init resume seed quiet", helps={"init": "continue from this model file (its "
                "configuration and weights; Adam restarts)"})
    return p


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    kw = dict(frames=a.frames_cached, size=a.size, ref_spp=a.ref_spp, cache_dir=a.cache,
              render=a.render, quiet=a.quiet)
    tr_clips = data.load_clips(parse_range(a.scenes), **kw)
    check_scenes(parse_range(a.scenes), tr_clips, a.cache, "jaxdenoise.rae.data")
    va_clips = data.load_clips(parse_range(a.val_scenes), **kw)
    need_data(tr_clips, va_clips, "sequences", a.cache, "jaxdenoise.rae.data")
    tr, va = prepare(tr_clips), prepare(va_clips)
    cfg = RAEConfig(tuple(int(c) for c in a.widths.split(",")), a.kernels, a.history,
                    a.guided, a.outlier_clamp, a.history_clamp, a.guide_floor)
    if a.crop % cfg.multiple:
        raise SystemExit(f"--crop {a.crop} is not a multiple of {cfg.multiple}")
    model = M.new_model(jax.random.PRNGKey(a.seed), cfg)
    init_meta = {}
    if a.init:
        model, init_meta = registry.load_file(a.init)
    elif a.init_weights:
        start, init_meta = registry.load_file(a.init_weights)
        model = model.replace(weights=matching_weights(model.weights, start.weights))
    model, hist = train(model, tr, va, frames=a.frames, tint=a.tint, exposure=a.exposure,
                        relmse_weight=a.relmse_weight, **train_kwargs(a))
    save_trained(a.out, model, hist, prog=PROG, argv=argv, loss="loss", data={
        "train_clips": len(tr_clips), "val_clips": len(va_clips), "size": a.size,
        "ref_spp": a.ref_spp, "spps": list(data.SPPS)},
        extra={"init": {k: v for k, v in init_meta.items() if k != "history"}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
