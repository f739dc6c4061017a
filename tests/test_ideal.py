"""The ideal linear filter: exact on synthetic data, chunking-invariant, and a lower bound of the
fitted filters of the same (3x3) support on tracer renders."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import fit as F
from jaxdenoise.ideal import apply_linear, ideal_linear_filter
from jaxdenoise.frame import frame_from_render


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


def test_relmse_weights_minimise_relmse_and_unknown_losses_are_named():
    rng = np.random.default_rng(3)
    ref = rng.random((6, 7, 3)).astype(np.float32) * np.array([0.05, 1.0, 4.0], np.float32)
    x = ref[None] + rng.normal(size=(8, 6, 7, 3)).astype(np.float32) * 0.2
    rel = lambda y: float(np.mean((np.asarray(y) - ref) ** 2 / (ref ** 2 + 0.01)))
    by = {loss: ideal_linear_filter(x, ref, radius=1, loss=loss).filtered for loss in ("mse", "relmse")}
    assert rel(by["relmse"]) < rel(by["mse"])
    assert np.mean((by["mse"] - ref) ** 2) < np.mean((by["relmse"] - ref) ** 2)
    with pytest.raises(ValueError, match="unknown loss"):
        ideal_linear_filter(x, ref, loss="l1")


def test_ideal_is_below_every_fitted_filter_of_the_same_support(render_small):
    """On N = 16 renders (48 equations per pixel for 9 weights, so the bound is not trivial) the
    ideal 3x3 filter's MSE is below that of the Gaussian, bilateral and joint bilateral filters
    of radius 1 (the study's, through the albedo-demodulating pipeline) fitted on those renders."""
    from studies.fitting_ideal import same_support
    size, n = (16, 16), 16
    noisy = [frame_from_render(render_small("cornell", spp=4, seed=s, size=size)) for s in range(n)]
    ref = render_small("cornell", spp=64, seed=99, size=size).buffers["color"]
    res = ideal_linear_filter(np.stack([f.color for f in noisy]), ref, radius=1, ridge=1e-4)
    ideal_mse = float(np.mean((np.asarray(res.filtered) - ref[None]) ** 2))
    for name, d in same_support(1).items():
        fitted = F.fit(d, noisy, [ref] * n, loss="mse", max_steps=30)
        assert ideal_mse < fitted.report["train_loss"] <= fitted.report["initial_loss"], name
