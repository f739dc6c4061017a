"""What the training command lines (``kpcn.train``, ``rae.train``, ``layer_embedding.train``,
``mlp.train``) share: their common options, the keyword arguments those options give a
``train`` function, and the end of a run (the model file with its meta, the checkpoint
removed, the meta printed).

A command line names the common options it has, in the order its help lists them, and adds
its own between them with ``argparse``; where its defaults or help texts differ from the
usual ones it passes them (``add_options``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence

from . import registry

__all__ = ["OPTIONS", "add_options", "check_scenes", "checkpoint_path", "command_line",
           "need_data", "run_meta", "save_trained", "train_kwargs", "write_model"]

_GIVEN = object()   # no usual value: the command line gives its own

# dest -> argparse settings; the flag is "--" + dest with "-" for "_"
OPTIONS = {
    "out": dict(default=_GIVEN, help="model file to write"),
    "scenes": dict(default=_GIVEN, help="training scene numbers"),
    "val_scenes": dict(default="0-3", help="held-out scenes (early stopping)"),
    "size": dict(type=int, default=_GIVEN, help="image size of the cached renders"),
    "ref_spp": dict(type=int, default=_GIVEN, help="reference spp of the cache"),
    "cache": dict(default=_GIVEN, help="cache directory"),
    "render": dict(action="store_true", help="render missing scenes (default: use the cached "
                                             "ones only)"),
    "steps": dict(type=int, default=100000, help="training steps at most"),
    "minutes": dict(type=float, default=60.0, help="training time at most"),
    "batch": dict(type=int, default=8, help="crops per step"),
    "crop": dict(type=int, default=48, help="crop side"),
    "margin": dict(type=int, default=8, help="crop border left out of the loss"),
    "lr": dict(type=float, default=1e-3, help="Adam step size"),
    "eval_every": dict(type=int, default=100, help="steps between held-out checks"),
    "patience": dict(type=int, default=10, help="held-out checks without progress"),
    "resume": dict(action="store_true", help="continue an interrupted run from its checkpoint "
                                             "(OUT.ckpt.jdn), to the same result as an "
                                             "uninterrupted run"),
    "init": dict(default="", help=_GIVEN),
    "devices": dict(type=int, default=0, help="split each batch over the first N local "
                                              "devices (0: all of them; --batch must be a "
                                              "multiple of N)"),
    "seed": dict(type=int, default=0),
    "quiet": dict(action="store_true"),
}


def add_options(parser: argparse.ArgumentParser, names: str, helps: dict | None = None,
                **defaults) -> None:
    """Adds the options ``names`` (dests of ``OPTIONS``, separated by spaces) to ``parser`` in
    that order. ``defaults`` (by dest) and ``helps`` (dest -> text) replace the usual default
    and help text; an option without a usual one must be given it. Raises ValueError on a
    dest that is not in ``OPTIONS``, a default or help for an option not named, or a missing
    one."""
    names_ = names.split()
    helps = helps or {}
    unknown = [n for n in names_ if n not in OPTIONS]
    stray = [k for k in (*defaults, *helps) if k not in names_]
    if unknown or stray:
        raise ValueError(f"unknown options {unknown}, or settings {stray} of options not "
                         f"named in {names!r}")
    for name in names_:
        kw = dict(OPTIONS[name])
        if name in defaults:
            kw["default"] = defaults[name]
        if name in helps:
            kw["help"] = helps[name]
        missing = [k for k, v in kw.items() if v is _GIVEN]
        if missing:
            raise ValueError(f"option {name!r} has no usual {' or '.join(missing)}: give one")
        parser.add_argument("--" + name.replace("_", "-"), **kw)


def checkpoint_path(out: str) -> str:
    """The checkpoint of a run writing the model file ``out``: OUT.ckpt.jdn beside it."""
    return out.removesuffix(".jdn") + ".ckpt.jdn"


def train_kwargs(args: argparse.Namespace) -> dict:
    """The keyword arguments of a ``train`` function that the common options ``steps minutes
    batch crop margin lr eval_every patience resume seed quiet`` (and ``devices``, where the
    command line has it) give, with the checkpoint beside ``args.out``."""
    kw = dict(steps=args.steps, minutes=args.minutes, batch=args.batch, size=args.crop,
              margin=args.margin, lr=args.lr, eval_every=args.eval_every,
              patience=args.patience, seed=args.seed, checkpoint=checkpoint_path(args.out),
              resume=args.resume, quiet=args.quiet)
    if hasattr(args, "devices"):
        kw["devices"] = args.devices or "local"
    return kw


def need_data(train: Sequence, held_out: Sequence, what: str, cache: str,
              module: str) -> None:
    """Raises SystemExit when there is no training or no held-out data (``what``: "pairs",
    "sequences"), naming ``cache`` and the ``module`` that renders them."""
    if not train or not held_out:
        raise SystemExit(f"no cached training or held-out {what} under {cache}; render them "
                         f"with python -m {module}")


def check_scenes(requested: Sequence[int], items: Sequence, cache: str, module: str) -> None:
    """Raises SystemExit when ``items`` (pairs or clips named "proc<s>/...", ``scene_pairs``;
    other renderers' files may be among them) hold none of the ``requested`` procedural scenes,
    and says on stderr how many they hold, when some are missing: the cache is keyed by the
    tracer's source, so after a change to the tracer a run would otherwise train on what else
    it has, or fail later, without naming the cause."""
    from jaxdenoise.kpcn.data import procedural_scene
    found = len({procedural_scene(i.name) for i in items} - {None})
    if requested and not found:
        raise SystemExit(f"none of the {len(requested)} training scenes is cached under {cache} "
                         f"for this tracer (the cache is keyed by its source); render them with "
                         f"python -m {module} --scenes ... (or pass --render)")
    if found < len(requested):
        print(f"note: {found} of {len(requested)} training scenes are cached under {cache}; "
              "training on those", file=sys.stderr)


def command_line(prog: str, argv: Sequence[str] | None) -> str:
    """``prog`` and the arguments of the run (``argv``, or the process's when None)."""
    return prog + " " + " ".join(sys.argv[1:] if argv is None else argv)


def run_meta(hist, loss: str = "relmse") -> dict:
    """The meta of a training run's History: steps_run, best_step, val_<loss>_initial,
    val_<loss>_best, train_seconds and the history itself."""
    return {"steps_run": hist.steps, "best_step": hist.best_step,
            f"val_{loss}_initial": hist.val[0], f"val_{loss}_best": min(hist.val),
            "train_seconds": round(hist.seconds, 1), "history": dataclasses.asdict(hist)}


def write_model(out: str, model, meta: dict, checkpoint: str) -> None:
    """Saves ``model`` with ``meta`` to ``out`` (``registry.save``), removes the run's
    ``checkpoint`` and prints the meta (its history left out) as JSON."""
    registry.save(out, model, meta)
    if os.path.exists(checkpoint):
        os.remove(checkpoint)
    print(json.dumps({k: v for k, v in meta.items() if k != "history"}, indent=1))


def save_trained(out: str, model, hist, *, prog: str, argv: Sequence[str] | None, data: dict,
                 loss: str = "relmse", extra: dict | None = None) -> dict:
    """The end of a training command line: ``write_model`` of the meta {command, ``data``
    (what it trained on), ``run_meta(hist, loss)``, ``extra``}, the checkpoint being
    ``checkpoint_path(out)``. Returns the meta."""
    meta = {"command": command_line(prog, argv), **data, **run_meta(hist, loss),
            **(extra or {})}
    write_model(out, model, meta, checkpoint_path(out))
    return meta
