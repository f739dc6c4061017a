"""Solvers by name, stepped one iteration at a time so that every fit reports its loss history.

``SOLVERS`` maps a name to (library, form): the residual form feeds least-squares solvers the
per-pixel residual vector, the scalar form feeds minimisers its sum of squares (the loss).

- ``lm``: ``jaxopt.LevenbergMarquardt`` (residual; Jacobian materialised by forward mode for at
  most ``MATERIALIZE_MAX`` parameters, Cholesky solve, else matrix-free CG);
- ``gauss_newton``: ``jaxopt.GaussNewton`` (residual; CG on J^T J);
- ``lbfgs``: ``jaxopt.LBFGS`` (scalar; zoom line search, step cap ``LBFGS_MAX_STEPSIZE``);
- ``optx_lm``, ``optx_dogleg``: ``optimistix.LevenbergMarquardt`` / ``optimistix.Dogleg`` through
  the least-squares interface (residual); LM's initial damping is set from the start's J^T J
  (see ``OptimistixStepper``);
- ``optx_bfgs``: ``optimistix.BFGS`` through the minimisation interface (scalar).

A solver may also be passed as an object: an optimistix least-squares solver or minimiser
instance, or a jaxopt solver class (or a ``functools.partial`` of one, to set its options).
Stopping: jaxopt's own criterion (``state.error <= tol``) or optimistix's ``terminate`` (rtol =
atol = tol); the caller caps the iterations. No optax anywhere.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxopt
import jaxopt.base
import optimistix as optx

from jaxdenoise.xla import jit

SOLVERS = {
    "lm": ("jaxopt", "residual"),
    "gauss_newton": ("jaxopt", "residual"),
    "lbfgs": ("jaxopt", "scalar"),
    "optx_lm": ("optimistix", "residual"),
    "optx_dogleg": ("optimistix", "residual"),
    "optx_bfgs": ("optimistix", "scalar"),
}
MATERIALIZE_MAX = 256
LM_TAU = 1e-3
# jaxopt's LBFGS caps the line-search step at 1 by default. Its first direction is -grad, and a
# relMSE of ~1e-2 has gradients of ~1e-2 in z, so the unit step moves z by ~1e-2: Armijo holds
# but the strong-Wolfe curvature condition cannot, the zoom search fails at iteration 1-2 and
# the fit stops far from the optimum (seen on a-trous). A larger cap lets the first step reach
# the curvature it needs; later quasi-Newton directions are scaled and take steps near 1.
LBFGS_MAX_STEPSIZE = 1e3


def form_of(solver) -> str:
    """'residual' or 'scalar': which form of the loss ``solver`` (name or object) consumes."""
    if isinstance(solver, str):
        if solver not in SOLVERS:
            raise ValueError(f"unknown solver {solver!r}; known: {', '.join(SOLVERS)}")
        return SOLVERS[solver][1]
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        return "residual"
    if isinstance(solver, optx.AbstractMinimiser):
        return "scalar"
    cls = solver.func if isinstance(solver, functools.partial) else solver
    if isinstance(cls, type) and issubclass(cls, (jaxopt.LevenbergMarquardt, jaxopt.GaussNewton)):
        return "residual"
    if isinstance(cls, type) and issubclass(cls, jaxopt.base.IterativeSolver):
        return "scalar"
    raise TypeError(f"solver must be one of {', '.join(SOLVERS)}, an optimistix solver instance "
                    f"or a jaxopt solver class, got {solver!r}")


def make_stepper(solver, fn, *, tol: float, n_params: int):
    """A stepper over ``fn(z, data)`` (residual vector or scalar, as ``form_of(solver)`` says)."""
    if isinstance(solver, str):
        solver = {
            "lm": lambda: functools.partial(
                jaxopt.LevenbergMarquardt, materialize_jac=n_params <= MATERIALIZE_MAX,
                solver="cholesky" if n_params <= MATERIALIZE_MAX else "cg"),
            "gauss_newton": lambda: jaxopt.GaussNewton,
            "lbfgs": lambda: functools.partial(jaxopt.LBFGS, max_stepsize=LBFGS_MAX_STEPSIZE),
            "optx_lm": lambda: optx.LevenbergMarquardt(rtol=tol, atol=tol),
            "optx_dogleg": lambda: optx.Dogleg(rtol=tol, atol=tol),
            "optx_bfgs": lambda: optx.BFGS(rtol=tol, atol=tol),
        }[solver]()
    if isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        return OptimistixStepper(solver, fn)
    key = "residual_fun" if form_of(solver) == "residual" else "fun"
    return JaxoptStepper(solver(**{key: fn, "tol": tol, "maxiter": 10 ** 6}))


class JaxoptStepper:
    """init / step / done over a jaxopt IterativeSolver, each jitted once."""

    def __init__(self, solver):
        self.solver = solver
        self.name = type(solver).__name__
        self.init = jit(solver.init_state)
        self.step = jit(lambda z, state, data: tuple(solver.update(z, state, data))[:2])

    def done(self, z, state, data) -> tuple[bool, str]:
        if bool(getattr(state, "failed_linesearch", False)):
            return True, "line search failed (no further decrease found)"
        return bool(state.error <= self.solver.tol), "converged"


class OptimistixStepper:
    """init / step / done over an optimistix solver, following its manual-stepping interface."""

    def __init__(self, solver, fn):
        self.solver = solver
        self.name = type(solver).__name__
        with_aux = lambda y, args: (fn(y, args), None)
        opts, tags = {}, frozenset()

        def init(z, data):
            state = solver.init(with_aux, z, data, opts, jax.eval_shape(fn, z, data), None, tags)
            if isinstance(solver, optx.LevenbergMarquardt):
                # optimistix starts LM at damping 1 / step size = 1 whatever the problem's scale;
                # our residuals are per-pixel means (J^T J ~ 1e-3..1e-2), so that is a tiny
                # gradient step that took ~10 iterations to grow. Start at Marquardt's
                # tau max diag(J^T J), tau = LM_TAU (Madsen, Nielsen & Tingleff 2004, eq. 3.14).
                jtj = jnp.sum(jnp.square(jax.jacfwd(fn)(z, data)), axis=0)
                step = 1.0 / (LM_TAU * jnp.maximum(jnp.max(jtj), 1e-30))
                state = eqx.tree_at(lambda s: s.search_state.step_size, state, step)
            return state

        def step(z, state, data):
            z, state, _ = solver.step(with_aux, z, data, opts, state, tags)
            return z, state

        self.init = eqx.filter_jit(init)
        self.step = eqx.filter_jit(step)
        self._terminate = eqx.filter_jit(
            lambda z, state, data: solver.terminate(with_aux, z, data, opts, state, tags))

    def done(self, z, state, data) -> tuple[bool, str]:
        done, result = self._terminate(z, state, data)
        if not bool(done):
            return False, ""
        ok = bool(result == optx.RESULTS.successful)
        return True, "converged" if ok else f"stopped: {optx.RESULTS[result]}"
