"""The ideal linear filter: exact on synthetic data, chunking-invariant, and a lower bound of the
fitted filters of the same (3x3) support on tracer renders."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import filters
from jaxdenoise import fit as F
from jaxdenoise.ideal import apply_linear, ideal_linear_filter


def test_recovers_a_known_spatially_varying_linear_filter_exactly():
    rng = np.random.default_rng(1)
    x = rng.random((6, 9, 11, 3)).astype(np.float32)           # N C = 18 rows >= K = 9
    w = rng.normal(size=(9, 11, 9)).astype(np.float32)
    targets = np.asarray(apply_linear(x, jnp.asarray(w), 1))
    res = ideal_linear_filter(x, targets, radius=1, ridge=0.0, chunk_rows=4)
    # interior: the weights themselves; borders repeat edge pixels, so only their output is unique
    np.testing.assert_allclose(res.weights[1:-1, 1:-1], w[1:-1, 1:-1], atol=2e-3)
    np.testing.assert_allclose(res.filtered, targets, atol=2e-3)


def test_chunking_does_not_change_the_answer_and_bad_input_is_named():
    rng = np.random.default_rng(2)
    x = rng.random((3, 7, 5, 3)).astype(np.float32)
    ref = x.mean(0)
    a = ideal_linear_filter(x, ref, radius=1, chunk_rows=3).weights
    b = ideal_linear_filter(x, ref, radius=1, chunk_rows=16).weights
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        ideal_linear_filter(np.where(x > 0.5, np.nan, x), ref)
    with pytest.raises(ValueError, match="does not match"):
        ideal_linear_filter(x, ref[:, :3])
    black = ideal_linear_filter(np.zeros_like(x), np.zeros_like(ref), radius=1)
    assert np.all(np.isfinite(black.weights))


def _gaussian3(frame, p):
    return filters.gaussian(frame.color, p["sigma_s"], radius=1)


def _bilateral3(frame, p):
    return filters.bilateral(frame.color, p["sigma_s"], p["sigma_color"], radius=1)


def test_ideal_is_below_every_fitted_filter_of_the_same_support(render_small):
    size = (16, 16)
    noisy = [render_small("cornell", spp=4, seed=s, size=size).frame for s in range(4)]
    ref = render_small("cornell", spp=64, seed=99, size=size).frame.color
    res = ideal_linear_filter(np.stack([f.color for f in noisy]), ref, radius=1, ridge=1e-4)
    ideal_mse = float(np.mean((np.asarray(res.filtered) - ref[None]) ** 2))
    for fn, p0 in ((_gaussian3, {"sigma_s": 1.0}),
                   (_bilateral3, {"sigma_s": 1.0, "sigma_color": 0.5})):
        fitted = F.fit(fn, noisy, [ref] * 4, params0=p0, loss="mse", max_steps=30)
        assert ideal_mse < fitted.report["train_loss"] < fitted.report["initial_loss"] * 1.0001
