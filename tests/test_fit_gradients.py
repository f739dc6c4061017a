"""The fit objective's derivatives against central finite differences in float64: the custom
JVP wrapper of ``fit.core.Problem`` (host callbacks; the scalar form's g . dz and the residual
form's J dz, J from forward mode through ``forward.without_custom_vjp``), through each
parameterisation (global, the tiles' bilinear maps, the pixel maps with their smoothness
penalty).

Every component of the gradient and every column of the Jacobian is compared with
(f(z + e u_i) - f(z - e u_i)) / 2e, e = 1e-5, on two 6x7 frames. Measured on these cases, the
error max |analytic - fd| / max |fd| is 2.6e-8 (global gradient), 1.0e-8 (tiles), 5.7e-9
(pixel), 2-5e-9 (Jacobians), 6.5e-11 (pixel penalty): float64 truncation ~e^2 and rounding
~1e-16 / e. TOL = 1e-6 leaves 40x of room, and each check also makes sure that a gradient
wrong by 1e-4 of its largest entry in one entry fails the same comparison.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise.classical import JointBilateral
from jaxdenoise.fit import core
from jaxdenoise.fit import parameterisation as pz
from jaxdenoise.frame import Frame

EPS, TOL, WRONG = 1e-5, 1e-6, 1e-4
H, W = 6, 7


def _f64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64)
                        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def _frame(seed):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(H, W, 3)) * 0.15 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return Frame(color=rng.random((H, W, 3)) + 0.1, albedo=0.2 + 0.8 * rng.random((H, W, 3)),
                 normal=n, depth=2 + 0.05 * rng.random((H, W, 1)))


def _error(analytic, fd):
    return float(np.max(np.abs(analytic - fd)) / np.max(np.abs(fd)))


def _assert_matches(analytic, fd, what):
    """analytic agrees with fd within TOL, and the same comparison rejects a wrong one."""
    analytic, fd = np.asarray(analytic), np.asarray(fd)
    assert np.max(np.abs(fd)) > 1e-8, what            # the function depends on z here
    assert _error(analytic, fd) < TOL, (what, _error(analytic, fd))
    wrong = analytic.copy()
    k = np.unravel_index(np.argmax(np.abs(fd)), fd.shape)
    wrong[k] += WRONG * np.max(np.abs(fd))
    assert _error(wrong, fd) > TOL, what


def _fd(fn, z):
    """Central differences of fn (scalar or vector valued) along every coordinate of z:
    (size,) for a scalar fn, (m, size) for a vector one."""
    cols = []
    for i in range(z.size):
        u = jnp.zeros_like(z).at[i].set(EPS)
        cols.append((np.asarray(fn(z + u)) - np.asarray(fn(z - u))) / (2 * EPS))
    return np.stack(cols, axis=-1)


# (parameterisation, free parameters): sizes 4, 2 * 2x3 tiles, 1 * 6x7 pixels
CASES = [("global", None), ("tiles", ("sigma_color", "sigma_n")), ("pixel", ("sigma_color",))]


@pytest.mark.parametrize("kind,free", CASES)
def test_objective_wrapper_matches_finite_differences(kind, free):
    with jax.enable_x64(True):
        d = _f64(JointBilateral(sigma_s=1.2, sigma_color=0.4, sigma_n=8.0, sigma_depth=0.1,
                                radius=1))
        _, apply, start, _ = core.resolve(d)
        frames = [_f64(_frame(0)), _f64(_frame(1))]
        refs = [np.asarray(f.color) * 0.8 + 0.05 for f in frames]
        batched, ref = core.stack(frames, refs)
        free = tuple(start) if free is None else free
        param = pz.make(kind, {n: start[n] for n in free}, batched.shape, tiles=(2, 3),
                        smoothness=0.05)
        fixed = {n: v for n, v in start.items() if n not in free}
        data = (_f64(batched), jnp.asarray(ref, jnp.float64), fixed, jnp.int32(-1))
        prob = core.Problem(apply, param, "relmse")
        # a start off the uniform init (log p moves by ~0.2, 4.6 x 0.05: tiles and pixels differ
        # from each other and the pixel penalty is not zero, while every weight still matters)
        z = jnp.asarray(param.init(start), jnp.float64) + 0.05 * jnp.asarray(
            np.random.default_rng(2).normal(size=param.size))

        g = jax.jit(jax.grad(prob.scalar_fn))(z, data)        # through the custom JVP wrapper
        _assert_matches(g, _fd(lambda z: prob.objective(z, data), z), f"{kind} gradient")
        jac = jax.jit(jax.jacfwd(prob.residual_fn))(z, data)  # J dz, column by column
        _assert_matches(jac, _fd(lambda z: prob._res(z, data), z), f"{kind} Jacobian")
        # the two forms are one objective: sum of squared residuals == scalar, 2 J^T r == g
        r = np.asarray(prob._res(z, data))
        assert float(np.sum(r ** 2)) == pytest.approx(float(prob.objective(z, data)), rel=1e-12)
        np.testing.assert_allclose(2 * np.asarray(jac).T @ r, g, rtol=1e-9,
                                   atol=1e-12 * np.abs(g).max())
        if kind == "pixel":
            pen = lambda z: jnp.sum(jnp.square(param.penalty(z)))  # noqa: E731
            gp = jax.grad(pen)(z)
            _assert_matches(gp, _fd(pen, z), "pixel penalty")
            assert np.abs(gp).max() > 0.1 * np.abs(g).max()     # it weighs in the objective
