"""Property-based tests (hypothesis) of the cross filter: constants stay constant, outputs lie
within the per-channel range of their taps, scale invariance of the variance-normalised colour
term, constant per-pixel maps equal scalars. One jitted function (fixed 7x9 shape) serves all
examples, so nothing recompiles."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from filters_data import H, SCALAR_PARAMS, W, make
from jaxdenoise import filters as F

ALL = ("spatial", "color_var", "luminance_svgf", "normal", "depth", "depth_svgf", "albedo",
       "roughness", "objectid")
NAMES = ("sigma_s", "color_k", "sigma_l", "sigma_n", "sigma_depth", "sigma_z", "sigma_albedo",
         "sigma_roughness")
R = 2
_jbf = jax.jit(lambda x, g, p: F.joint_bilateral(x, g, p, radius=R, factors=ALL))

seeds = st.integers(0, 2 ** 16)
log_sigma = st.floats(-2.0, 2.0)
SETTINGS = settings(max_examples=15, deadline=None, derandomize=True)  # same cases in every CI run


def _params(seed, spread):
    rng = np.random.default_rng(seed)
    return {k: np.float32(SCALAR_PARAMS[k] * 10.0 ** (spread * rng.uniform(-1, 1))) for k in NAMES}


@SETTINGS
@given(seeds, st.floats(-1e3, 1e6), log_sigma)
def test_constant_image_stays_constant(seed, c, spread):
    x, g = make(seed)
    out = _jbf(np.full_like(x, np.float32(c)), g, _params(seed, spread))
    np.testing.assert_allclose(out, np.float32(c), rtol=1e-5, atol=1e-6)


@SETTINGS
@given(seeds, log_sigma)
def test_output_within_min_max_of_its_taps(seed, spread):
    x, g = make(seed)
    x = x * np.float32(10.0 ** (seed % 5 - 2))
    out = np.asarray(_jbf(x, g, _params(seed, spread)))
    pad = np.pad(x, ((R, R), (R, R), (0, 0)), constant_values=np.nan)
    win = np.stack([pad[i:i + H, j:j + W] for i in range(2 * R + 1) for j in range(2 * R + 1)])
    lo, hi = np.nanmin(win, axis=0), np.nanmax(win, axis=0)
    tol = 1e-5 * np.abs(x).max()
    assert (out >= lo - tol).all() and (out <= hi + tol).all()


@SETTINGS
@given(seeds, st.floats(-2.0, 3.0), log_sigma)
def test_scale_invariance_with_variance(seed, log_s, spread):
    """Scaling colour by s and its variance by s^2 scales the output by s: Rousselle's and
    SVGF's colour terms are normalised by the variance, up to their epsilon (1e-10). Scales
    keep the variance >= 1e-6 (10^4 eps): at s = 1e-3 the epsilon alone moves outputs by
    ~3e-4 relative, which is the epsilon working, not a failure of invariance."""
    x, g = make(seed)
    g = dict(g, variance=g["variance"] + np.float32(0.01))
    s = np.float32(10.0 ** log_s)
    p = _params(seed, spread)
    a = _jbf(x * s, dict(g, variance=g["variance"] * s * s), p)
    b = _jbf(x, g, p) * s
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6 * s)


@SETTINGS
@given(seeds, log_sigma)
def test_constant_maps_equal_scalars(seed, spread):
    x, g = make(seed)
    p = _params(seed, spread)
    maps = {k: np.full((H, W), v, np.float32) for k, v in p.items()}
    np.testing.assert_allclose(_jbf(x, g, maps), _jbf(x, g, p), rtol=1e-5, atol=1e-6)
