"""Train the per-pixel parameter network end to end through the filter (Kalantari et al. 2015,
Sec. 4.3: the loss is the error of the *filtered* image, back-propagated through the filter).

Loss: relMSE of the filtered patch interior against the reference. Optimiser: ``jaxopt.LBFGS``
run for a few iterations on each mini-batch of patches in turn, warm-started from the previous
weights (``jaxdenoise.training``: patches are drawn with a seeded numpy generator, so a run is
deterministic for a seed). After every round the held-out loss decides early stopping, and the
run's state is checkpointed (``--resume`` continues an interrupted run).

Start: the filter's parameters are first fitted globally on the training renders
(``jaxdenoise.fit``) and become the model's ``defaults``; with its
output layer at zero the network then predicts exactly that global fit everywhere, so training
starts from the baseline it has to beat and early stopping can only keep something better on
the held-out set.

Data: the built-in training scenes at several spp and seeds, plus procedural scenes
(``tracer.procedural``, rendered and cached by ``jaxdenoise.kpcn.data``, centre-cropped to
``--size``) and optionally other renderers' files (``--files``, ``kpcn.data.folder_pairs``);
the held-out set is other seeds of the built-in scenes and other procedural scenes. Every
image is trained on in each of its ``variance.buffer_sets`` (with and without the
direct/indirect split, with its own and with an estimated variance), so the model learns to
work on whatever a file carries, Cycles' files without a variance included.

The shipped model ``jaxdenoise/models/mlp.jdn`` is trained by::

    nice -n 10 python -m jaxdenoise.mlp.train --out jaxdenoise/models/mlp.jdn
"""

from __future__ import annotations

import argparse
import os
import time
from typing import NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import registry
from jaxdenoise.frame import Frame, stack_frames
from jaxdenoise.xla import jit
from jaxdenoise.mlp import features as F
from jaxdenoise.mlp import model as M
from jaxdenoise.progress import Progress
from jaxdenoise.variance import buffer_sets
from jaxdenoise.training import History, LBFGSRounds, fit_model
from jaxdenoise.training_cli import add_options, command_line, write_model

__all__ = ["Example", "Batch", "render_examples", "file_examples", "with_buffer_sets",
           "make_batch", "loss", "train", "main"]

PROG = "python -m jaxdenoise.mlp.train"


class Example(NamedTuple):
    """One training image: a noisy frame, its reference colour (H, W, 3), and its spp."""
    frame: Frame
    reference: np.ndarray
    spp: int
    name: str


class Batch(NamedTuple):
    """B patches: stacked frames (B, P, P, C) per field, raw features (B, P, P, F), references
    (B, P, P, 3). The loss counts only the interior, ``margin`` pixels in from each side."""
    frames: Frame
    features: jax.Array
    references: jax.Array


# -- data -------------------------------------------------------------------------------------

def _render_cached(scene, spp, seed, size, cache_dir):
    """``tracer.render_cached`` under ``cache_dir`` (None: no cache). Returns a Frame."""
    from jaxdenoise.frame import frame_from_render
    from tracer.cache import render_cached
    return frame_from_render(render_cached(scene, cache_dir=cache_dir, spp=spp, seed=seed,
                                           width=size, height=size))


def render_examples(scenes: Sequence[str], spps: Sequence[int], seeds: Sequence[int], *,
                    size: int, ref_spp: int, cache_dir: Optional[str] = None,
                    quiet: bool = False) -> list[Example]:
    """Noisy renders of every (scene, spp, seed) and one reference per scene (seed 10**6)."""
    jobs = [(s, p, k) for s in scenes for p in spps for k in seeds]
    out = []
    with Progress(len(jobs) + len(scenes), "render", quiet=quiet) as bar:
        refs = {}
        for s in scenes:
            refs[s] = np.asarray(_render_cached(s, ref_spp, 10**6, size, cache_dir).color)
            bar.update(1, scene=s)
        for s, p, k in jobs:
            out.append(Example(_render_cached(s, p, k, size, cache_dir), refs[s], p,
                               f"{s}/{p}spp/seed{k}"))
            bar.update(1, scene=s)
    return out


def procedural_examples(scenes: Sequence[int], *, size: int, source_size: int, ref_spp: int,
                        spps: Sequence[int], cache_dir: Optional[str],
                        quiet: bool = False) -> list[Example]:
    """Renders of procedural scenes (``jaxdenoise.kpcn.data.load_pairs``: rendered at
    ``source_size`` and cached there), centre-cropped to ``size`` x ``size``."""
    from jaxdenoise.kpcn.data import load_pairs
    if size > source_size:
        raise ValueError(f"procedural renders of {source_size} px cannot be cropped to {size}")
    o = (source_size - size) // 2
    sl = (slice(o, o + size), slice(o, o + size))
    crop = lambda f: Frame(*[None if b is None else np.asarray(b)[sl] for b in f])
    pairs = load_pairs(scenes, size=source_size, ref_spp=ref_spp, spps=spps,
                       cache_dir=cache_dir, quiet=quiet)
    return [Example(crop(p.frame), p.reference[sl], p.spp, p.name) for p in pairs]


def file_examples(folders: Sequence[str], held_out: Sequence[int],
                  quiet: bool = False) -> tuple[list[Example], list[Example]]:
    """(training, held-out) examples of folders of other renderers' files
    (``kpcn.data.held_out_split``: scenes ``proc<N>`` with N in ``held_out`` are held out)."""
    from jaxdenoise.kpcn.data import held_out_split
    examples = lambda pairs: [Example(p.frame, p.reference, p.spp, p.name) for p in pairs]
    train, held = held_out_split(folders, held_out, quiet=quiet)
    return examples(train), examples(held)


# the buffers the MLP and its filter can read; the others (motion, ids, ...) are dropped, so
# that examples differ only in what ``buffer_sets`` varies
_KEPT = ("color", "albedo", "normal", "depth", "variance", "direct", "indirect",
         "direct_variance", "indirect_variance")


def with_buffer_sets(examples: Sequence[Example]) -> list[Example]:
    """Every example in each of its ``variance.buffer_sets`` (the MLP needs a variance: one is
    estimated where a file has none), keeping only the buffers of ``_KEPT``."""
    out = []
    for e in examples:
        frame = Frame(**{k: getattr(e.frame, k) for k in _KEPT})
        out += [e._replace(frame=f) for f in buffer_sets(frame)]
    return out


def global_fit(filt, examples: Sequence[Example], steps: int, frames: int = 48,
               quiet: bool = False):
    """The filter fitted on the examples at once (L-BFGS, relMSE; one value per parameter,
    per level for per-level parameters): the baseline the MLP starts from.
    At most ``frames`` examples with the buffers of the first one (a fit stacks its frames),
    evenly strided over the list (so over scenes, spp and seeds): the fit's cost grows with
    the pixels, its 4-8 parameters need far fewer."""
    from jaxdenoise.fit import fit
    examples = [e for e in examples if e.frame.present() == examples[0].frame.present()]
    ex = list(examples)[::max(1, -(-len(examples) // frames))]
    return fit(filt, [e.frame for e in ex], [e.reference for e in ex],
               parameterisation="per_level", max_steps=steps, quiet=quiet).denoiser


def make_batch(examples: Sequence[Example], feats: Sequence[jax.Array], rng: np.random.Generator,
               n: int, patch: int) -> Batch:
    """``n`` random ``patch`` x ``patch`` crops, each from a random example (features of the
    whole image were computed beforehand, so crops see their true neighbourhood).

    The crops of a batch share one set of buffers (they are stacked): the first example is
    drawn from all, the others from those with its buffers, so that every example is drawn
    equally often."""
    first = int(rng.integers(0, len(examples)))
    bufs = examples[first].frame.present()
    same = [i for i, e in enumerate(examples) if e.frame.present() == bufs]
    idx = [first] + [same[j] for j in rng.integers(0, len(same), n - 1)]
    crops, fs, rs = [], [], []
    for i in idx:
        h, w = examples[i].frame.shape
        y, x = rng.integers(0, h - patch + 1), rng.integers(0, w - patch + 1)
        sl = (slice(y, y + patch), slice(x, x + patch))
        crops.append(Frame(*[None if b is None else np.asarray(b)[sl]
                             for b in examples[i].frame]))
        fs.append(feats[i][sl])
        rs.append(examples[i].reference[sl])
    frames = stack_frames(crops)
    return Batch(frames, jnp.stack(fs), jnp.asarray(np.stack(rs), jnp.float32))


# -- loss and optimisation ---------------------------------------------------------------------

def loss(weights: dict, model: M.MLP, batch: Batch, margin: int) -> jax.Array:
    """Mean over patches of the relMSE of the filtered interior against the reference."""
    from jaxdenoise.metrics import relmse
    m = model.replace(weights=weights)

    def one(frame, feats, ref):
        out = m.filter_with(M.params_from_features(m, feats))(frame).color
        inner = (slice(margin, out.shape[0] - margin), slice(margin, out.shape[1] - margin))
        return relmse(out[inner], ref[inner])

    return jnp.mean(jax.vmap(one)(batch.frames, batch.features, batch.references))


def train(model: M.MLP, examples: Sequence[Example], val_examples: Sequence[Example], *,
          rounds: int = 30, iters: int = 4, batch: int = 8, patch: int = 32, margin: int = 6,
          val_batches: int = 2, patience: int = 6, seed: int = 0, diverged: float = 2.0,
          checkpoint: Optional[str] = None, resume: bool = False,
          quiet: bool = False, devices="local") -> tuple[M.MLP, History]:
    """Train ``model``'s weights through ``jaxdenoise.training.fit_weights``; returns the model
    with the best held-out weights and the History (one step per round).

    Each round runs ``iters`` L-BFGS iterations on a fresh mini-batch of ``batch`` patches.
    The held-out loss is the mean over ``val_batches`` fixed batches of patches of
    ``val_examples``; training stops after ``patience`` rounds without improvement.
    A round whose held-out loss exceeds ``diverged`` times the best is undone (training goes on
    from the best weights). ``checkpoint``, ``resume``: the run's state after every round, and
    whether to start from it. ``devices``: the devices the patches of a batch are split over
    (``jaxdenoise.training.fit_weights``; default every local device).
    """
    names, spp_feat = model.config.features, "spp" in model.config.features
    compute = jit(F.compute_features, static_argnums=1)
    feats = lambda ex: [compute(e.frame, names, e.spp if spp_feat else None) for e in ex]
    tr_feats, va_feats = feats(examples), feats(val_examples)
    vrng = np.random.default_rng(seed + 1)
    val = [make_batch(val_examples, va_feats, vrng, batch, patch) for _ in range(val_batches)]
    weights, hist = fit_model(
        model, model.weights, loss, margin,
        lambda rng: make_batch(examples, tr_feats, rng, batch, patch), val,
        optimizer=LBFGSRounds(iters), steps=rounds, eval_every=1, patience=patience,
        undo_above=diverged, seed=seed, checkpoint=checkpoint, resume=resume, quiet=quiet,
        name="train mlp", devices=devices)
    return model.replace(weights=weights), hist


# -- command line ------------------------------------------------------------------------------

def _ints(s):
    return [int(v) for v in s.split(",") if v]


def _parser():
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Train the Kalantari-style per-pixel filter-parameter MLP through the filter "
                    "on tracer renders of built-in scenes, and save it as a denoiser file (.jdn).")
    p.add_argument("--out", default="jaxdenoise/models/mlp.jdn", help="model file to write")
    p.add_argument("--method", default="joint_bilateral",
                   help="registered filter whose parameters the MLP predicts (joint_bilateral "
                        "or atrous)")
    p.add_argument("--params", default="", help="comma list of parameters to predict "
                   "(default: all of the method's parameters)")
    p.add_argument("--hidden", default="10", help="hidden layer sizes, comma list (default 10)")
    p.add_argument("--scenes", default="cornell,whiteroom,manylights", help="training scenes")
    p.add_argument("--spp", default="1,2,4,8,16,32,64", help="sample counts of noisy renders")
    p.add_argument("--seeds", default="1,2", help="render seeds for training")
    p.add_argument("--val-seeds", default="3", help="render seeds held out for early stopping")
    p.add_argument("--procedural", default="0-23", help="procedural training scenes, e.g. 0-23 "
                   "('' for none; rendered into --procedural-cache when missing)")
    p.add_argument("--val-procedural", default="48-51",
                   help="procedural scenes held out for early stopping")
    p.add_argument("--procedural-cache", default="out/kpcn_data",
                   help="EXR cache of procedural renders (shared with KPCN)")
    p.add_argument("--procedural-size", type=int, default=80,
                   help="render size of procedural scenes (cropped to --size)")
    p.add_argument("--procedural-ref-spp", type=int, default=512)
    p.add_argument("--files", nargs="*", default=[], help="folders of other renderers' files "
                   "to train on too (kpcn.data.folder_pairs); their scenes proc<N> with N in "
                   "--val-procedural are held out")
    p.add_argument("--init", choices=("global", "default"), default="global",
                   help="start from the global least-squares fit on the training renders "
                        "(default) or from the method's default parameters")
    p.add_argument("--init-steps", type=int, default=30, help="L-BFGS steps of the global fit")
    p.add_argument("--init-frames", type=int, default=48,
                   help="training renders the global fit uses at most (evenly strided)")
    p.add_argument("--size", type=int, default=64, help="render width = height in pixels")
    p.add_argument("--ref-spp", type=int, default=1024, help="samples of the references")
    p.add_argument("--cache", default="out/mlp_data", help="EXR cache of renders ('' for none)")
    p.add_argument("--rounds", type=int, default=60, help="mini-batch rounds at most")
    p.add_argument("--iters", type=int, default=4, help="L-BFGS iterations per mini-batch")
    p.add_argument("--batch", type=int, default=8, help="patches per mini-batch")
    p.add_argument("--patch", type=int, default=32, help="patch side in pixels")
    p.add_argument("--margin", type=int, default=6, help="patch border left out of the loss")
    p.add_argument("--val-batches", type=int, default=2, help="held-out batches of patches")
    p.add_argument("--patience", type=int, default=10, help="early-stopping patience (rounds)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation and patches")
    p.add_argument("--checkpoint", default="", help="checkpoint .jdn, removed at the end "
                   "(default: out/NAME.ckpt.jdn)")
    p.add_argument("--init-model", default="", help="start from this model file (its "
                   "features, normalisation and weights)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from "
                   "--checkpoint, to the same result as an uninterrupted run")
    add_options(p, "devices quiet")
    return p


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    t0 = time.perf_counter()
    scenes = [s for s in a.scenes.split(",") if s]
    kw = dict(size=a.size, ref_spp=a.ref_spp, cache_dir=a.cache or None, quiet=a.quiet)
    tr = render_examples(scenes, _ints(a.spp), _ints(a.seeds), **kw)
    va = render_examples(scenes, _ints(a.spp), _ints(a.val_seeds), **kw)
    from jaxdenoise.kpcn.data import parse_range
    pkw = dict(size=a.size, source_size=a.procedural_size, ref_spp=a.procedural_ref_spp,
               spps=_ints(a.spp), cache_dir=a.procedural_cache or None, quiet=a.quiet)
    tr += procedural_examples(parse_range(a.procedural), **pkw)
    va += procedural_examples(parse_range(a.val_procedural), **pkw)
    files_tr, files_va = file_examples(a.files, parse_range(a.val_procedural), a.quiet)
    tr, va = with_buffer_sets(tr + files_tr), with_buffer_sets(va + files_va)
    t_render = time.perf_counter() - t0
    names = F.available_features(tr[0].frame)
    names = tuple(n for n in names if all(n in F.available_features(e.frame) for e in tr))
    compute = jit(F.compute_features, static_argnums=1)
    stats = F.feature_stats([compute(e.frame, names) for e in tr])
    filt = registry.load(a.method)
    t1 = time.perf_counter()
    if a.init == "global" and not (a.resume or a.init_model):
        filt = global_fit(filt, tr, a.init_steps, a.init_frames, a.quiet)
    t_fit = time.perf_counter() - t1
    params = tuple(p for p in a.params.split(",") if p) or tuple(filt.parameters())
    cfg = M.MLPConfig(names, params, tuple(_ints(a.hidden)))
    model = M.new_model(jax.random.PRNGKey(a.seed), cfg, *stats, filt)
    if a.init_model:  # its features, normalisation and weights
        model = registry.load_file(a.init_model)[0]
    # not next to OUT: inside the package a stray checkpoint would ship as package data
    ckpt = a.checkpoint or os.path.join("out", os.path.basename(a.out).removesuffix(".jdn")
                                        + ".ckpt.jdn")
    model, hist = train(model, tr, va, rounds=a.rounds, iters=a.iters, batch=a.batch,
                        patch=a.patch, margin=a.margin, val_batches=a.val_batches,
                        patience=a.patience, seed=a.seed,
                        checkpoint=ckpt, resume=a.resume, quiet=a.quiet,
                        devices=a.devices or "local")
    meta = {"command": command_line(PROG, argv),
            "scenes": scenes, "spp": _ints(a.spp), "seeds": _ints(a.seeds),
            "val_seeds": _ints(a.val_seeds), "procedural": a.procedural,
            "val_procedural": a.val_procedural, "files": a.files,
            "n_train": len(tr), "n_val": len(va),
            "size": a.size, "ref_spp": a.ref_spp,
            "init": f"model {a.init_model}" if a.init_model else a.init,
            "global_fit": ({k: np.asarray(v).tolist() for k, v in model.defaults.items()}
                           if a.init == "global" else None),
            "seed": a.seed, "rounds_run": hist.steps, "best_round": hist.best_step,
            "val_relmse_initial": hist.val[0], "val_relmse_best": min(hist.val),
            "train_seconds": round(hist.seconds, 1), "render_seconds": round(t_render, 1),
            "global_fit_seconds": round(t_fit, 1),
            "total_seconds": round(time.perf_counter() - t0, 1)}
    write_model(a.out, model, meta, ckpt)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
