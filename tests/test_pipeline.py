"""Demodulation pipeline, parameterisations and the method registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import metrics, params
from jaxdenoise.frame import Frame, FrameError
from jaxdenoise.methods import METHODS, Method, get_method, register
from jaxdenoise.pipeline import demodulate, denoise, remodulate


def _frame(h=16, w=12, seed=0):
    rng = np.random.default_rng(seed)
    f32 = lambda a: np.asarray(a, np.float32)
    n = rng.normal(size=(h, w, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.random((h, w, 3))
    albedo[:3] = 0.0  # an emitter / miss band: no albedo
    direct, indirect = rng.random((h, w, 3)), 0.5 * rng.random((h, w, 3))
    var = lambda: f32(0.01 * rng.random((h, w, 1)))
    return Frame(color=f32(direct + indirect), albedo=f32(albedo), normal=f32(n),
                 depth=f32(2 + rng.random((h, w, 1))), variance=var(), direct=f32(direct),
                 indirect=f32(indirect), direct_variance=var(), indirect_variance=var())


def test_demodulation_round_trip_and_zero_albedo():
    f = _frame()
    illum, var = demodulate(f.color, f.albedo, f.variance)
    assert np.isfinite(illum).all() and np.isfinite(var).all()
    np.testing.assert_allclose(illum[:3], f.color[:3])  # zero albedo: left undivided
    np.testing.assert_allclose(remodulate(illum, f.albedo), f.color, rtol=1e-6, atol=1e-7)
    g = jax.grad(lambda a: jnp.sum(demodulate(f.color, a)[0]))(jnp.asarray(f.albedo))
    assert np.isfinite(g).all()


def test_split_direct_indirect_through_identity_filter():
    f = _frame()
    seen = []

    def identity(x, v, frame):
        seen.append(v is not None)
        return x

    np.testing.assert_allclose(denoise(f, identity), f.color, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(denoise(f._replace(direct=None), identity), f.color, rtol=1e-5)
    assert all(seen)


@pytest.mark.parametrize("name", sorted(["gaussian", "bilateral", "joint_bilateral", "atrous",
                                         "svgf_spatial"]))
def test_method_runs_denoises_and_differentiates(name):
    m = get_method(name)
    f = _frame()
    p0 = m.default_params()
    assert all(float(jnp.min(v)) > 0 for v in p0.values())
    ref = np.asarray(f.color)
    rng = np.random.default_rng(1)
    noisy = f._replace(direct=f.direct + np.float32(0.05) * rng.normal(size=ref.shape).astype(np.float32))

    def loss(p, color):
        return metrics.relmse(m.apply(noisy._replace(color=color), p), ref)

    (value, (gp, gc)) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(p0, noisy.color)
    assert np.isfinite(float(value))
    assert all(np.isfinite(v).all() for v in gp.values())
    assert np.isfinite(gc).all()


def test_registry_errors():
    f = _frame()
    with pytest.raises(KeyError, match="unknown method 'nope'.*gaussian"):
        get_method("nope")
    with pytest.raises(FrameError, match="normal"):
        get_method("joint_bilateral").apply(f._replace(normal=None))
    with pytest.raises(ValueError, match="takes parameters"):
        get_method("gaussian").apply(f, {"sigma": 1.0})
    with pytest.raises(ValueError, match="already registered"):
        register(METHODS["gaussian"])
    m = Method("test_identity", (), "identity", lambda: {"a": 1.0}, lambda frame, p: frame.color)
    register(m)
    try:
        assert get_method("test_identity").apply(f) is f.color
    finally:
        METHODS.pop("test_identity")


@pytest.mark.parametrize("kind", params.KINDS)
def test_parameterisation_round_trip(kind):
    p = {"a": jnp.array([1e-6, 1.0, 1e6]), "b": jnp.float32(0.3)}
    u = params.to_unconstrained(p, kind)
    back = params.to_positive(u, kind)
    for k in p:
        np.testing.assert_allclose(back[k], p[k], rtol=1e-5)
    with pytest.raises(ValueError, match="'b' must be positive"):
        params.to_unconstrained({"b": 0.0}, kind)
    with pytest.raises(ValueError, match="unknown parameterisation"):
        params.to_positive(u, "exp")
