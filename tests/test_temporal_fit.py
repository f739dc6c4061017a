"""Fitting SVGF's parameters on whole sequences (jaxdenoise.temporal.fitting + jaxdenoise.fit).

Tiny synthetic sequences (exact references); two a-trous levels keep the compilations short.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise.frame import FrameError
from jaxdenoise.temporal import SVGF
from jaxdenoise.temporal.fitting import Strips, evaluate_sequence, fit_sequence, pack, unpack
from jaxdenoise.temporal.sequence import stack_frames
from jaxdenoise.temporal.svgf import SVGFConfig
from jaxdenoise.temporal.synthetic import layered_sequence

T, H, W = 8, 16, 24
START = SVGF(config=SVGFConfig(levels=2))


@pytest.fixture(scope="module")
def train():
    return layered_sequence(T, H, W, pan=12.0, noise=0.5, seed=2)


@pytest.fixture(scope="module")
def held_out():
    return layered_sequence(T, H, W, pan=12.0, noise=0.5, seed=3)


def test_pack_unpack_round_trip(train):
    noisy, _ = train
    strip = pack(noisy)
    assert strip.color.shape == (H, T * W, 3)
    back, direct = unpack(strip, T), stack_frames(noisy)
    for name in direct.present():
        np.testing.assert_array_equal(np.asarray(getattr(back, name)),
                                      np.asarray(getattr(direct, name)), err_msg=name)


def test_alpha_gradient_matches_finite_differences(train):
    """d(mean per-frame relMSE)/d(alpha) through the whole scan, against central differences.

    alpha 0.37 is above 1/history for most pixel-frames (where the loss depends on it) and
    not a round number: history lengths are rational (means of tap lengths), and at a round
    alpha such as 0.3 = 1/(10/3) some pixels sit exactly on the kink of max(alpha, 1/h)."""
    noisy, refs = train
    strips = Strips(START, T)
    strip = pack(noisy)
    ref = jnp.asarray(np.concatenate([r.color for r in refs], axis=1))

    @jax.jit
    @jax.value_and_grad
    def loss(alpha):  # one compilation for the gradient and the three values
        x = strips.replace_parameters(alpha=alpha)(strip).color
        return jnp.mean((x - ref) ** 2 / (ref ** 2 + 0.01))

    a, eps = 0.37, 3e-3
    g = float(loss(jnp.float32(a))[1])
    fd = (float(loss(jnp.float32(a + eps))[0]) - float(loss(jnp.float32(a - eps))[0])) / (2 * eps)
    assert abs(g) > 1e-4
    assert g == pytest.approx(fd, rel=0.01)


def test_fit_lowers_held_out_per_frame_relmse(train, held_out):
    """Fitting alpha and sigma_l on one sequence lowers the mean per-frame relMSE on another
    (different noise seed) below the defaults'."""
    noisy, refs = train
    r = fit_sequence(START, noisy, refs, free=("alpha", "sigma_l"), held_out=held_out,
                     max_steps=4)
    rep = r.report
    assert isinstance(r.denoiser, SVGF) and r.denoiser.config == START.config
    assert rep["train_loss"] < 0.97 * rep["initial_loss"]
    assert rep["held_out_loss"] < 0.97 * rep["held_out_initial_loss"]
    assert 1e-3 <= float(r.denoiser.alpha) <= 1.0
    assert float(r.denoiser.sigma_n) == float(START.sigma_n)  # not free: unchanged
    # evaluate_sequence scores the same objective as the fit's report
    assert evaluate_sequence(r.denoiser, *held_out) == pytest.approx(
        rep["held_out_loss"], rel=1e-4)


def test_bad_sequence_fits_are_refused(train, held_out):
    noisy, refs = train
    with pytest.raises(ValueError, match="global"):
        fit_sequence(START, noisy, refs, parameterisation="pixel")
    with pytest.raises(ValueError, match="references"):
        fit_sequence(START, noisy, refs[:-1])
    with pytest.raises(ValueError, match="held-out sequences have"):
        fit_sequence(START, noisy, refs, held_out=(held_out[0][:4], held_out[1][:4]))
    with pytest.raises(ValueError, match="unknown parameter"):
        fit_sequence(START, noisy, refs, free=("taa_alpha",))
    bad = list(noisy)
    color = bad[5].color.copy()
    color[0, 0, 0] = np.inf
    bad[5] = bad[5]._replace(color=color)
    with pytest.raises(FrameError, match="sequence 0 frame 5: color"):
        fit_sequence(START, bad, refs)
