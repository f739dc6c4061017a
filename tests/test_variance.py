"""estimate_variance: the spatial luminance-moment variance (jaxdenoise.variance)."""
import numpy as np
import pytest

from jaxdenoise.frame import Frame
from jaxdenoise.variance import estimate_variance
from jaxdenoise.xla import jit


def _flat_guides(h, w):
    normal = np.zeros((h, w, 3), np.float32)
    normal[..., 2] = 1
    return dict(albedo=np.full((h, w, 3), 0.5, np.float32), normal=normal,
                depth=np.full((h, w, 1), 2.0, np.float32))


def test_zero_on_a_constant_image():
    f = Frame(np.full((9, 11, 3), 0.3, np.float32), **_flat_guides(9, 11))
    v = np.asarray(jit(estimate_variance)(f))
    assert v.shape == (9, 11, 1) and v.dtype == np.float32
    assert np.all(v == 0)


@pytest.mark.parametrize("guides", [True, False])
def test_close_to_the_known_variance_of_a_noisy_image(guides):
    rng = np.random.default_rng(0)
    h, w, sigma = 64, 64, 0.1
    noise = rng.normal(0, sigma, (h, w, 1)).astype(np.float32)
    color = 0.5 + np.repeat(noise, 3, -1)  # the same noise in R, G, B: luminance noise sigma
    f = Frame(color, **(_flat_guides(h, w) if guides else {}))
    v = np.asarray(estimate_variance(f))  # 3x3: unbiased, but a 9-sample estimate per pixel
    assert abs(np.mean(v) / sigma ** 2 - 1) < 0.05
    wide = np.asarray(estimate_variance(f, radius=3))  # 49 samples: each pixel close
    assert abs(np.mean(wide) / sigma ** 2 - 1) < 0.05
    assert np.percentile(wide, 10) > 0.6 * sigma ** 2 and np.percentile(wide, 90) < 1.4 * sigma ** 2


def test_edges_of_the_guides_keep_a_step_out_of_the_variance():
    # two noise-free halves of different brightness and depth: the step is signal, not noise
    h, w = 16, 16
    g = _flat_guides(h, w)
    color = np.full((h, w, 3), 0.2, np.float32)
    color[:, w // 2:] = 0.8
    g["depth"][:, w // 2:] = 5.0
    assert np.max(np.asarray(estimate_variance(Frame(color, **g)))) < 1e-4
    assert np.max(np.asarray(estimate_variance(Frame(color)))) > 0.01  # colour alone sees it


def test_finite_at_the_extremes_scales_with_the_square_and_input_untouched():
    """Finite and non-negative from 0 to 3e38; at 1e-6 and 1e6 the estimate of level x an image
    is level^2 x that of the image (computed in float64), as a variance must be."""
    base = np.random.default_rng(1).random((8, 8, 3))
    g = _flat_guides(8, 8)
    g["depth"][:] = 0.0  # depth 0 everywhere: the relative depth weight stays defined
    unit = np.asarray(estimate_variance(Frame(base.astype(np.float32), **g)), np.float64)
    assert unit.max() > 0.01
    for level in (0.0, 1e-30, 1e-6, 1e6, 3e38):
        color = (level * base).astype(np.float32)
        before = color.copy()
        v = np.asarray(estimate_variance(Frame(color, **g)))
        assert np.all(np.isfinite(v)) and np.all(v >= 0), level
        if level in (1e-6, 1e6):
            np.testing.assert_allclose(v, level ** 2 * unit, rtol=1e-5, atol=0, err_msg=level)
        assert np.array_equal(color, before)
