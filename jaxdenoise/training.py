"""One training loop for the learned denoisers (the MLP and KPCN), with checkpoints and resume.

A run alternates optimiser updates on random mini-batches with held-out evaluations:

    for step in 1..steps:
        weights, opt_state, loss = optimizer.update(weights, opt_state, next_batch(rng))
        every ``eval_every`` steps: v = val_loss(weights); keep the best weights; stop after
        ``patience`` evaluations without progress, or after ``minutes``

The optimiser is ``Adam`` (one step per batch, Kingma and Ba 2015) or ``LBFGSRounds`` (a few
jaxopt L-BFGS iterations per batch, warm-started from the previous weights). After every
evaluation the whole state (weights, the best weights, the optimiser's state, the random
generator's state, the history) is written atomically to ``checkpoint``; ``resume=True`` starts
from it and reaches the same weights as an uninterrupted run of the same seed (the batches are
drawn from the restored generator, so the arithmetic is the same).

Data parallelism (``devices``, default every local device): with several devices the loop
builds a 1-D ``jax.sharding.Mesh`` over them (axis ``"batch"``), splits each batch's leading
axis over it (``NamedSharding(mesh, P("batch"))``), keeps the weights and the optimiser's state
replicated, and jits the step with replicated outputs. The losses are means over the batch, so
XLA's partitioner sums the per-device gradients with one all-reduce and every device applies
the same update: the same run as on one device, up to the order of the float32 summation. A
batch whose size the device count does not divide is refused (no padding: a padded sample
would change the mean). One device (or ``devices=None``) is the plain single-device loop.
Several processes (multi-host) are not supported: every batch is drawn from one generator and
one process writes the checkpoint; a multi-host run would need each process to feed its own
share through ``jax.make_array_from_process_local_data``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable, Optional, Sequence, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import store
from .progress import Progress
from .xla import jit

__all__ = ["Adam", "LBFGSRounds", "History", "Checkpoint", "fit_weights", "fit_model",
           "objective", "evaluator", "Objective", "mesh_of", "shard_batch", "split_batches"]

BATCH_AXIS = "batch"


@dataclasses.dataclass(frozen=True)
class Objective:
    """``(weights, (model, batch)) -> loss(weights, model, batch, margin)``: a learned model's
    loss in the loop's form, the model travelling with the batch (its arrays are data, not
    constants of the compilation). ``per_example``: of (model, batch), only the batch has the
    batch axis first (the part a multi-device run splits; the model is replicated)."""

    loss: Callable
    margin: int

    def __call__(self, weights, data):
        return self.loss(weights, data[0], data[1], self.margin)

    @staticmethod
    def per_example(data):
        return (False, True)


@functools.lru_cache(maxsize=None)
def objective(loss: Callable, margin: int) -> Objective:
    """``Objective(loss, margin)``, one object per (loss, margin): it keys compilations."""
    return Objective(loss, margin)


@functools.lru_cache(maxsize=None)
def evaluator(loss: Callable, margin: int) -> Callable:
    """``objective(loss, margin)``, jitted once: the held-out loss of a batch."""
    return jit(objective(loss, margin))


def _finite(tree) -> jax.Array:
    return jnp.all(jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(tree)]))


@dataclasses.dataclass(frozen=True)
class Adam:
    """Adam (Kingma and Ba 2015, Algorithm 1): one update per batch; a batch whose gradient is
    not finite (an extreme crop) is skipped instead of poisoning the weights."""

    lr: float = 1e-3
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8

    def init(self, weights):
        zeros = jax.tree.map(jnp.zeros_like, weights)
        return (zeros, zeros, jnp.zeros((), jnp.int32))

    def update(self, loss, weights, state, batch, sharding=None):
        """One step: (weights, state, loss value). ``sharding``: where the outputs go (the
        replicated sharding of a multi-device run; None: jit's default placement)."""
        return _adam_step(sharding)(self, loss, weights, state, batch)


def _jit_kwargs(sharding) -> dict:
    return {} if sharding is None else {"out_shardings": sharding}


@functools.lru_cache(maxsize=None)
def _adam_step(sharding):
    return jit(_adam_update, static_argnums=(0, 1), **_jit_kwargs(sharding))


def _adam_update(opt: Adam, loss, weights, state, batch):
    value, grads = jax.value_and_grad(loss)(weights, batch)
    m, v, t = state
    t = t + 1
    m = jax.tree.map(lambda a, g: opt.b1 * a + (1 - opt.b1) * g, m, grads)
    v = jax.tree.map(lambda a, g: opt.b2 * a + (1 - opt.b2) * g * g, v, grads)
    c1, c2 = 1 - opt.b1 ** t, 1 - opt.b2 ** t
    new = jax.tree.map(lambda p, a, b: p - opt.lr * (a / c1) / (jnp.sqrt(b / c2) + opt.eps),
                       weights, m, v)
    ok = _finite(grads)
    pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
    return (jax.tree.map(pick, new, weights), jax.tree.map(pick, (m, v, t), state), value)


@dataclasses.dataclass(frozen=True)
class LBFGSRounds:
    """``iters`` iterations of ``jaxopt.LBFGS`` on each batch, from the previous weights (no
    state carried between batches), with a backtracking line search on the Armijo condition
    (sufficient decrease; it traces the loss three times, the zoom search eight).

    A pair (s, y) with s.y <= 0 is left out of the history (its rho set to 0, the scale gamma
    kept): the skipped update of Nocedal and Wright, "Numerical Optimization" (2006), Sec. 7.2,
    which keeps the inverse Hessian positive definite and so every direction downhill (jaxopt
    keeps every pair). A network whose last layer starts at zero is concave along its first
    gradient step: there a search that also asks for the curvature condition fails for every
    step up to 1, and the pair of that step points the next direction uphill."""

    iters: int = 4
    history_size: int = 10

    def init(self, weights):
        return ()

    def update(self, loss, weights, state, batch, sharding=None):
        """(weights, state, loss value) after ``iters`` iterations; ``sharding`` as
        ``Adam.update``'s."""
        weights, value = _lbfgs_run(self, loss, sharding)(weights, batch)
        return weights, state, value


@functools.lru_cache(maxsize=None)
def _lbfgs_run(opt: LBFGSRounds, loss, sharding):
    import jaxopt

    fun = jax.value_and_grad(loss)
    search = jaxopt.BacktrackingLineSearch(fun=fun, value_and_grad=True, condition="armijo")
    solver = jaxopt.LBFGS(fun=fun, value_and_grad=True, maxiter=opt.iters, tol=1e-9,
                          history_size=opt.history_size, linesearch=search)

    def step(carry):
        w, state, batch = carry
        last = state.iter_num % opt.history_size  # the slot this iteration's pair fills
        new_w, new = solver.update(w, state, batch)
        curved = new.rho_history[last] > 0
        new = new._replace(rho_history=new.rho_history.at[last].set(
                               jnp.where(curved, new.rho_history[last], 0.0)),
                           gamma=jnp.where(curved, new.gamma, state.gamma))
        return new_w, new, batch

    def running(carry):
        state = carry[1]
        return (state.iter_num < opt.iters) & (state.error > solver.tol)

    def run(weights, batch):
        state = solver.init_state(weights, batch)
        w, state, _ = jax.lax.while_loop(running, step, (weights, state, batch))
        return w, state.value

    return jit(run, **_jit_kwargs(sharding))


@dataclasses.dataclass
class History:
    """step: the steps evaluated (0 first); val: held-out loss there; train: mean batch loss
    since the previous evaluation; best_step; steps run; seconds of training."""

    step: list = dataclasses.field(default_factory=list)
    val: list = dataclasses.field(default_factory=list)
    train: list = dataclasses.field(default_factory=list)
    best_step: int = 0
    steps: int = 0
    seconds: float = 0.0


class Checkpoint(eqx.Module):
    """Everything a resumed run needs that is an array: the current and the best weights and
    the optimiser's state (the rest, JSON, is the file's meta). A file of ``jaxdenoise.store``'s
    format; ``store.load`` refuses any other class in it."""

    weights: Any
    best: Any
    opt_state: Any


def _save(path, weights, best, opt_state, meta) -> None:
    store.save(path, Checkpoint(weights, best, opt_state), {"Checkpoint": Checkpoint}, meta)


def _restore(path):
    return store.load(path, {"Checkpoint": Checkpoint})


def _resolve_devices(devices) -> list:
    """``"local"``: every local device; an int n: the first n of them; None: none named (the
    default device); else the given devices. Refuses devices of another process."""
    if devices is None:
        return []
    if isinstance(devices, str):
        if devices != "local":
            raise ValueError(f"devices={devices!r}: expected 'local', an int, a sequence of "
                             "devices or None")
        return jax.local_devices()
    if isinstance(devices, int):
        local = jax.local_devices()
        if not 1 <= devices <= len(local):
            raise ValueError(f"devices={devices}: this process has {len(local)} local "
                             f"device(s)")
        return local[:devices]
    devs = list(devices)
    other = [d for d in devs if d.process_index != jax.process_index()]
    if other:
        raise ValueError(f"devices {other} belong to another process: multi-host training is "
                         "not supported (the module note says what it would need)")
    return devs


def mesh_of(devices: Union[str, int, Sequence, None] = "local") -> Optional[Mesh]:
    """The 1-D mesh (axis ``"batch"``) a run on ``devices`` splits its batches over; None for
    one device or ``devices=None`` (no sharding)."""
    devs = _resolve_devices(devices)
    return Mesh(np.array(devs), (BATCH_AXIS,)) if len(devs) > 1 else None


def shard_batch(batch, mesh: Mesh, per_example=True):
    """``batch`` on ``mesh``: the parts ``per_example`` marks (a pytree prefix of bools, or a
    function of the batch giving one) split along their leading axis, the rest replicated.
    Raises ValueError when a marked leaf's leading size is not a multiple of the devices."""
    n = mesh.size
    split = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    rep = NamedSharding(mesh, PartitionSpec())
    flags = per_example(batch) if callable(per_example) else per_example

    def put(flag, part):
        if not flag:
            return jax.device_put(part, rep)
        for leaf in jax.tree.leaves(part):
            size = np.shape(leaf)[0] if np.ndim(leaf) else None
            if size is None or size % n:
                raise ValueError(f"a batch of {size} examples (leaf of shape {np.shape(leaf)}) "
                                 f"does not split evenly over {n} devices: use a batch size "
                                 f"divisible by {n}, or fewer devices")
        return jax.device_put(part, split)

    return jax.tree.map(put, flags, batch)


def fit_weights(weights, loss: Callable, next_batch: Callable, val_loss: Callable, *,
                optimizer=Adam(), steps: int = 1000, eval_every: int = 100,
                patience: int = 10, minutes: float = math.inf, undo_above: float = math.inf,
                seed: int = 0, checkpoint: Optional[str] = None, resume: bool = False,
                quiet: bool = False, name: str = "train",
                devices: Union[str, int, Sequence, None] = "local", per_example=None):
    """Train ``weights`` (a pytree); returns (the best held-out weights, History).

    Args:
      loss: ``(weights, batch) -> scalar``, jittable (a hashable function: it keys the
        compilation cache, so pass the same object for runs that should share compilations).
      next_batch: ``rng -> batch`` (a numpy Generator; every random draw of the run goes
        through it, so that a resumed run draws the same batches).
      val_loss: ``weights -> float``, the held-out loss (fixed batches).
      optimizer: ``Adam(...)`` or ``LBFGSRounds(...)``.
      steps, eval_every, patience, minutes: stop after ``steps`` updates, after ``patience``
        evaluations without a better held-out loss, or after ``minutes`` of training.
      undo_above: an evaluation above ``undo_above`` times the best (or not finite) goes back
        to the best weights (one outlier batch threw them off).
      checkpoint, resume: the path written after every evaluation; start from it if it exists.
      devices: ``"local"`` (every local device, ``jax.local_devices()``), an int n (the first
        n), a sequence of devices, or None (the default device). With more than one the
        batches are split over them (module note): every batch size must be a multiple of
        their number. ``val_loss`` then receives the replicated weights; the returned weights
        are on the first device.
      per_example: which parts of a batch have the batch axis first (``shard_batch``); default
        the loss's own ``per_example`` (``objective`` losses: the batch, not the model), else
        every leaf.
    """
    devs = _resolve_devices(devices)
    mesh = mesh_of(devs)
    if mesh is None:  # the default device, or the one named
        rep, put_batch, on = None, lambda batch: batch, {}
        home = jax.default_device(devs[0]) if devs else nullcontext()
    else:
        marks = getattr(loss, "per_example", True) if per_example is None else per_example
        rep, home = NamedSharding(mesh, PartitionSpec()), nullcontext()
        put_batch, on = lambda batch: shard_batch(batch, mesh, marks), {"sharding": rep}
    with home:
        rng = np.random.default_rng(seed)
        opt_state = optimizer.init(weights)
        hist, best, best_val, since, start = History(), weights, math.inf, 0, 1
        if resume and checkpoint and Path(checkpoint).is_file():
            ck, meta = _restore(checkpoint)
            weights, best, opt_state = ck.weights, ck.best, ck.opt_state
            rng.bit_generator.state = meta["rng"]
            hist = History(**meta["history"])
            best_val, since, start = meta["best_val"], meta["since"], hist.steps + 1
        if rep is not None:
            weights, best, opt_state = jax.device_put((weights, best, opt_state), rep)
        if not hist.step:
            best_val = float(val_loss(weights))
            hist.step.append(0)
            hist.val.append(best_val)
        t0, recent, s = time.perf_counter() - hist.seconds, [], hist.steps
        with Progress(steps, name, quiet=quiet) as bar:
            bar.update(start - 1)
            for s in range(start, steps + 1):
                weights, opt_state, value = optimizer.update(loss, weights, opt_state,
                                                             put_batch(next_batch(rng)), **on)
                recent.append(float(value))
                bar.update(1, loss=recent[-1])
                done = time.perf_counter() - t0 > 60 * minutes or s == steps
                if s % eval_every and not done:
                    continue
                v = float(val_loss(weights))
                hist.step.append(s)
                hist.val.append(v)
                hist.train.append(float(np.mean(recent)))
                recent = []
                if math.isfinite(v) and v < best_val:
                    best, best_val, since, hist.best_step = weights, v, 0, s
                else:
                    since += 1
                    if not math.isfinite(v) or v > undo_above * best_val:
                        weights = best
                hist.steps, hist.seconds = s, time.perf_counter() - t0
                if checkpoint:
                    _save(checkpoint, weights, best, opt_state,
                          {"rng": rng.bit_generator.state, "history": dataclasses.asdict(hist),
                           "best_val": best_val, "since": since})
                bar.update(0, val=v, best=best_val)
                if since >= patience or done:
                    break
        hist.steps, hist.seconds = s, time.perf_counter() - t0
    if rep is not None:
        best = jax.device_put(best, devs[0])
    return best, hist


def split_batches(arrays, size: int) -> list:
    """``arrays`` (a NamedTuple of arrays sharing their leading axis) cut along it into
    consecutive batches of ``size`` (the last one shorter), each of the same NamedTuple;
    ``None`` fields stay ``None``."""
    n = len(arrays[0])
    return [type(arrays)(*[None if a is None else a[i:i + size] for a in arrays])
            for i in range(0, n, size)]


def fit_model(model, weights, loss: Callable, margin: int, next_batch: Callable,
              val_batches: Sequence, **options):
    """``fit_weights`` of a learned model's ``loss(weights, model, batch, margin)``
    (``objective``): each step trains on (``model``, ``next_batch(rng)``); the held-out loss
    is the mean of ``loss`` over ``val_batches`` (``evaluator``: jitted once). ``weights``:
    the model's trained arrays (a pytree); ``options``: ``fit_weights``'. Returns (the best
    weights, History)."""
    val_fn = evaluator(loss, margin)
    val_loss = lambda w: float(np.mean([val_fn(w, (model, b)) for b in val_batches]))  # noqa: E731
    return fit_weights(weights, objective(loss, margin), lambda rng: (model, next_batch(rng)),
                       val_loss, **options)
