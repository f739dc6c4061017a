"""The fitting core: ``fit`` a filter's parameters to (noisy frame, reference) pairs.

A fit never reimplements a filter: it takes a denoiser (``jaxdenoise.denoiser.Denoiser``, or a
method name; or any ``fn(frame, params) -> (H, W, 3)`` with start values), maps an
unconstrained vector z to the denoiser's named parameters
through a ``Parameterisation`` (bounded log space), and minimises the loss of ``losses.py`` over
the stacked training frames with a solver of ``solvers.py``:

    objective(z) = mean_{n,p,c} residual(apply(frame_n, params(z)), ref_n)^2 + penalty(z)^2.

Least-squares solvers see the residual vector [residual / sqrt(count), penalty], minimisers its
sum of squares; both are the same objective.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise.denoiser import Denoiser, ParameterError
from jaxdenoise.frame import Frame, FrameError, stack_frames, validate_frame
from jaxdenoise.xla import jit
from jaxdenoise.progress import Progress

from . import losses
from . import parameterisation as pz
from .forward import without_custom_vjp
from .solvers import form_of, make_stepper


@dataclasses.dataclass
class FitResult:
    """The fitted denoiser (same class and configuration as the one given, fitted leaves; None
    when a plain function was fitted), its parameters (fitted and fixed ones) and a report.

    ``report`` keys: method, solver, parameterisation, loss, n_params, bounds, iterations,
    converged, message, time_s (whole solve, compilation included), cpu_s (its CPU time, all
    threads), first_step_s (first iteration, which compiles), step_s (median later iteration), loss_history (train objective
    before each iteration and after the last), initial_loss, train_loss, held_out_loss (or
    None), held_out_initial_loss.
    """

    method: str
    params: dict
    report: dict
    denoiser: Denoiser | None = None


_TEMPLATES: dict = {}


def applier(denoiser: Denoiser) -> Callable:
    """``apply(frame, params) -> (H, W, 3)``: the denoiser with its named parameters replaced.

    One function per denoiser structure (class and static configuration), so that the fitting
    code's compiled problems are reused by every denoiser of that structure."""
    key = jax.tree_util.tree_structure(denoiser)
    if key not in _TEMPLATES:
        template = denoiser

        def apply(frame, params):
            return template.replace_parameters(**params)(frame).color

        _TEMPLATES[key] = apply
    return _TEMPLATES[key]


def resolve(method, params0=None) -> tuple[str, Callable, dict, Denoiser | None]:
    """(name, apply(frame, params), start params, denoiser or None) of a denoiser, a method
    name or a plain function (which needs ``params0``)."""
    if isinstance(method, str):
        from jaxdenoise import registry
        name, method = method, registry.load(method)
    elif isinstance(method, Denoiser):
        from jaxdenoise import registry
        name = registry.name_of(method)
    if isinstance(method, Denoiser):
        start = method.parameters()
        unknown = sorted(set(params0 or {}) - set(start))
        if unknown:
            raise ParameterError(f"{name} has no parameter(s) {', '.join(unknown)}; it takes "
                                 f"{', '.join(sorted(start))}")
        start.update({k: jnp.asarray(v, jnp.float32) for k, v in (params0 or {}).items()})
        return name, applier(method), start, method
    if callable(method):
        if not params0:
            raise ValueError("fitting a plain function needs params0 (its parameters' start)")
        return getattr(method, "__name__", "function"), method, dict(params0), None
    raise TypeError(f"method must be a Denoiser, a method name or a function, got {method!r}")


def stack(frames, references) -> tuple[Frame, jax.Array]:
    """Validate and stack frames (a Frame or a sequence) and references (arrays or Frames).

    Returns (Frame with a leading N axis, (N, H, W, 3) float32 references), new arrays: the
    caller's buffers are never modified.
    """
    frames = [frames] if isinstance(frames, Frame) else list(frames)
    refs = [references] if isinstance(references, Frame) or np.ndim(references) == 3 \
        else list(references)
    if not frames or len(frames) != len(refs):
        raise ValueError(f"need one reference per frame, got {len(frames)} frame(s) and "
                         f"{len(refs)} reference(s)")
    refs = [np.asarray(r.color if isinstance(r, Frame) else r, np.float32) for r in refs]
    for i, (f, r) in enumerate(zip(frames, refs)):
        validate_frame(f)
        if r.shape != tuple(np.shape(f.color)):
            raise FrameError(f"reference {i} has shape {r.shape} but frame {i}'s color is "
                             f"{np.shape(f.color)}")
        if not np.all(np.isfinite(r)):
            raise FrameError(f"reference {i} has {int((~np.isfinite(r)).sum())} NaN or Inf value(s)")
    present = frames[0].present()
    for i, f in enumerate(frames):
        if f.present() != present or f.shape != frames[0].shape:
            raise FrameError(f"frame {i} ({f.shape}, buffers {f.present()}) differs from frame 0 "
                             f"({frames[0].shape}, buffers {present}); fit frames of one size "
                             "with the same buffers together")
    batched = stack_frames(frames)
    return batched, jnp.asarray(np.stack(refs))


class Problem:
    """The objective of one (apply, parameterisation, loss) over data = (batched frames,
    references, fixed params, token).

    The filter is compiled once per derivative kind (loss, value and gradient, residual,
    residual and Jacobian) and reached from the solvers' own jitted steps through
    ``jax.pure_callback``, wrapped in ``jax.custom_jvp`` so that the solvers' forward and reverse
    derivatives stay exact: the tangent of the scalar form is g . dz, of the residual form J dz.
    The solver steps then compile only the solvers' logic, however many times they call the
    objective, and every solver reuses the same compiled filter. The Jacobian is materialised,
    (m, size), by forward mode through the filters' primal code (``forward.without_custom_vjp``:
    their custom VJPs are reverse-only, and transposing the reverse pass instead costs more per
    least-squares step: ``forward.py``), and memoised per (token, z), so a solver that asks for J dz
    repeatedly (CG in Gauss-Newton) pays once.
    """

    def __init__(self, apply: Callable, param: pz.Parameterisation, loss: str):
        self.apply, self.param, self.loss = apply, param, loss
        self.loss_value = jit(self._loss)
        # without a penalty the objective is the loss: one compilation, not two
        self.objective = jit(self._scalar) if param.kind == "pixel" else self.loss_value
        self._vg = jit(jax.value_and_grad(self._scalar))
        self._res = jit(self._residual)
        self._rj = None
        self._memo: dict = {}
        self.scalar_fn = self._with_callbacks(self.objective, self._value_grad_host, "scalar")
        self.residual_fn = self._with_callbacks(self._res, self._res_jac_host, "residual")

    def denoise(self, z, data):
        frames, _, fixed, _ = data
        params = {**fixed, **self.param.params(z)}
        return jax.vmap(self.apply, in_axes=(0, None))(frames, params)

    def _loss(self, z, data):
        return losses.value(self.denoise(z, data), data[1], self.loss)

    def _residual(self, z, data):
        r = losses.residual(self.denoise(z, data), data[1], self.loss)
        return jnp.concatenate([r.ravel() * (1.0 / math.sqrt(r.size)), self.param.penalty(z)])

    def _scalar(self, z, data):
        return self._loss(z, data) + jnp.sum(jnp.square(self.param.penalty(z)))

    def _memoised(self, kind, z, data, compute):
        key = (kind, int(data[3]), np.asarray(z).tobytes())
        if key not in self._memo:
            if len(self._memo) > 4:
                self._memo.clear()
            self._memo[key] = tuple(np.asarray(a) for a in compute(z, data))
        return self._memo[key]

    def _value_grad_host(self, z, data):
        return self._memoised("vg", z, data, self._vg)

    def residual_and_jacobian(self):
        """The jitted (z, data) -> (residual (m,), Jacobian (m, size)), built on first use."""
        if self._rj is None:
            r = without_custom_vjp(self._residual)
            self._rj = jit(lambda z, d: (r(z, d), jax.jacfwd(r)(z, d)))
        return self._rj

    def _res_jac_host(self, z, data):
        return self._memoised("rj", z, data, self.residual_and_jacobian())

    @staticmethod
    def _with_callbacks(primal, with_derivative, kind):
        def shapes(z, data):
            out = jax.eval_shape(primal, z, data)
            grad = jax.ShapeDtypeStruct(z.shape if kind == "scalar" else out.shape + z.shape,
                                        out.dtype)  # float32, or float64 under x64
            return out, grad

        @jax.custom_jvp
        def fn(z, data):
            return jax.pure_callback(lambda z, d: np.asarray(primal(z, d)),
                                     jax.eval_shape(primal, z, data), z, data)

        @fn.defjvp
        def _(primals, tangents):
            z, data = primals
            out, d = jax.pure_callback(with_derivative, shapes(z, data), z, data)
            return out, (jnp.vdot(d, tangents[0]) if kind == "scalar" else d @ tangents[0])

        return fn


@functools.lru_cache(maxsize=64)
def _problem(apply, param, loss):
    return Problem(apply, param, loss)


@functools.lru_cache(maxsize=128)
def _stepper(prob, solver, tol):
    fn = prob.residual_fn if form_of(solver) == "residual" else prob.scalar_fn
    return make_stepper(solver, fn, tol=tol, n_params=prob.param.size)


def _build(apply, param, loss, solver, tol):
    prob = _problem(apply, param, loss)
    try:
        return prob, _stepper(prob, solver, tol)
    except TypeError:  # an unhashable solver object: no cache
        return prob, _stepper.__wrapped__(prob, solver, tol)


_TOKENS = itertools.count()
MAX_JACOBIAN_PARAMS = 1024


def fit(method, frames, references, *, params0: dict | None = None,
        parameterisation: str = "global", loss: str = "relmse", solver: Any = "lbfgs",
        max_steps: int = 100, tol: float = 1e-6, bounds=None, free=None,
        fixed: dict | None = None, tiles: tuple[int, int] = (4, 4), smoothness: float = 1e-2,
        held_out=None, quiet: bool = True) -> FitResult:
    """Fit ``method``'s parameters to (frames, references) pairs.

    Args:
      method: a Denoiser (its named parameters are fitted; ``FitResult.denoiser`` is the same
        denoiser with the fitted values), a method name, or ``fn(frame, params) -> (H, W, 3)``.
      frames: a Frame or a sequence of Frames of one size (H, W) with the same buffers.
      references: (H, W, 3) arrays or Frames (their colour), one per frame.
      params0: start values (default: the denoiser's own parameters), positive.
      parameterisation: 'global', 'per_level', 'tiles' or 'pixel' (see ``parameterisation``).
      loss: 'relmse', 'mse', 'l1' or 'tonemapped_mse' (see ``losses``).
      solver: a name of ``solvers.SOLVERS`` or a solver object.
      max_steps, tol: iteration cap and the solver's tolerance.
      bounds: (lo, hi) for all parameters or a dict per name (default DEFAULT_BOUNDS).
      free: names to fit (default: all but ``fixed``); the others keep their start value.
      fixed: name -> value held constant (e.g. a guide switched off).
      tiles, smoothness: grid of the 'tiles' kind, penalty weight of the 'pixel' kind.
      held_out: optional (frames, references) scored after the fit (not used by it).
      quiet: no progress bar.
    """
    name, apply, start, denoiser = resolve(method, params0)
    fixed = dict(fixed or {})
    start.update(fixed)
    free = tuple(n for n in start if n not in fixed) if free is None else tuple(free)
    batched, refs = stack(frames, references)
    param = pz.make(parameterisation, {n: start[n] for n in free}, batched.shape,
                    bounds=bounds, tiles=tiles, smoothness=smoothness)
    fixed_all = {n: jnp.asarray(v, jnp.float32) for n, v in start.items() if n not in free}
    data = (batched, refs, fixed_all, jnp.int32(next(_TOKENS)))
    z = param.init(start)
    if param.size == 0:  # nothing free (e.g. every guide switched off): score, do not solve
        max_steps, solver = 0, "lbfgs"
    if form_of(solver) == "residual" and param.size > MAX_JACOBIAN_PARAMS:
        raise ValueError(f"{param.size} parameters: residual solvers materialise the Jacobian "
                         f"(at most {MAX_JACOBIAN_PARAMS}); use lbfgs or optx_bfgs, or fewer tiles")
    prob, stepper = _build(apply, param, loss, solver, tol)
    objective = prob.objective

    t0, c0 = time.perf_counter(), time.process_time()
    state = stepper.init(z, data) if max_steps else None
    history = [float(objective(z, data))]
    if not math.isfinite(history[0]):
        raise FloatingPointError(f"the loss at the start is {history[0]}: check the inputs")
    step_times, message, converged, it = [], "reached max_steps", False, 0
    with Progress(max_steps, f"fit {name} ({stepper.name})", quiet=quiet) as bar:
        for it in range(1, max_steps + 1):
            ts = time.perf_counter()
            z_new, state_new = stepper.step(z, state, data)
            value = float(objective(z_new, data))
            step_times.append(time.perf_counter() - ts)
            if not (math.isfinite(value) and bool(jnp.all(jnp.isfinite(z_new)))):
                message = f"stopped: non-finite loss at iteration {it}; kept iteration {it - 1}"
                it -= 1
                break
            z, state = z_new, state_new
            history.append(value)
            bar.update(1, loss=value)
            done, why = stepper.done(z, state, data)
            if done:
                converged, message = why == "converged", why
                break
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    params = {**fixed_all, **param.params(z)}
    report = dict(
        method=name, solver=stepper.name, parameterisation=parameterisation, loss=loss,
        n_params=param.size, bounds=dict(zip(param.names, param.bounds)), iterations=it,
        converged=converged, message=message, time_s=total, cpu_s=cpu,
        first_step_s=step_times[0] if step_times else 0.0,
        step_s=float(np.median(step_times[1:])) if len(step_times) > 1 else None,
        loss_history=history, initial_loss=float(prob.loss_value(param.init(start), data)),
        train_loss=float(prob.loss_value(z, data)), held_out_loss=None, held_out_initial_loss=None)
    if held_out is not None:
        hb, hr = stack(*held_out)
        if param.kind in ("tiles", "pixel") and hb.shape != batched.shape:
            raise FrameError(f"held-out frames are {hb.shape} but {param.kind} maps are "
                             f"{batched.shape}")
        held = (hb, hr, fixed_all, jnp.int32(next(_TOKENS)))
        report["held_out_loss"] = float(prob.loss_value(z, held))
        report["held_out_initial_loss"] = float(prob.loss_value(param.init(start), held))
    fitted = None if denoiser is None else denoiser.replace_parameters(**params)
    return FitResult(name, params, report, fitted)


@functools.lru_cache(maxsize=64)
def _evaluator(apply, loss):
    return jit(lambda params, frames, refs: losses.value(
        jax.vmap(apply, in_axes=(0, None))(frames, params), refs, loss))


def evaluate(method, params: dict | None, frames, references, *, loss: str = "relmse") -> float:
    """The loss of ``method`` (a denoiser, a name or a function) with ``params`` (None: the
    denoiser's own) over (frames, references) (mean over all)."""
    _, apply, start, _ = resolve(method, params)
    params = start if params is None else {**start, **params}
    batched, refs = stack(frames, references)
    params = {n: jnp.asarray(v, jnp.float32) for n, v in params.items()}
    return float(_evaluator(apply, loss)(params, batched, refs))
