"""Demodulation pipeline and parameterisations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import params
from jaxdenoise.pipeline import demodulate, filter_frame, remodulate
from guided_frames import guided_frame as _frame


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

    np.testing.assert_allclose(filter_frame(f, identity).color, f.color, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(filter_frame(f._replace(direct=None), identity).color, f.color,
                               rtol=1e-5)
    assert all(seen)


def test_filtered_variance_is_remodulated_and_the_halves_add():
    f = _frame()
    out = filter_frame(f, lambda x, v, frame: (x, v), need_variance=True)
    # identity filter: demodulating and remodulating gives each half's variance back
    np.testing.assert_allclose(out.variance, f.direct_variance + f.indirect_variance, rtol=1e-5)
    whole = filter_frame(f._replace(direct=None), lambda x, v, frame: (x, v))
    np.testing.assert_allclose(whole.variance, f.variance, rtol=1e-5)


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
