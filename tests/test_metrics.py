"""Metrics and the tonemapper against NumPy formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import metrics
from jaxdenoise.tonemap import srgb, to_png8, tonemap


@pytest.fixture(scope="module")
def pair():
    rng = np.random.default_rng(0)
    ref = (rng.random((12, 14, 3)) * 2).astype(np.float32)
    x = (ref + 0.2 * rng.normal(size=ref.shape)).astype(np.float32)
    return x, ref


def _np_tonemap(x):
    c = np.clip(x.astype(np.float64), 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _np_ssim(a, b):
    """Wang et al. 2004 with an 11-tap Gaussian (sigma 1.5), edge clamping, per channel."""
    k = np.exp(-0.5 * (np.arange(-5, 6) / 1.5) ** 2)
    k /= k.sum()

    def blur(img):
        h, w = img.shape
        p = np.pad(img, ((5, 5), (5, 5)), mode="edge")
        return sum(k[i] * k[j] * p[i:i + h, j:j + w] for i in range(11) for j in range(11))

    vals = []
    for c in range(a.shape[-1]):
        x, y = a[..., c], b[..., c]
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx ** 2, blur(y * y) - my ** 2, blur(x * y) - mx * my
        c1, c2 = 0.01 ** 2, 0.03 ** 2
        vals.append(((2 * mx * my + c1) * (2 * sxy + c2))
                    / ((mx ** 2 + my ** 2 + c1) * (sxx + syy + c2)))
    return np.mean(vals)


def test_metrics_match_numpy(pair):
    x, ref = pair
    x64, r64 = x.astype(np.float64), ref.astype(np.float64)
    np.testing.assert_allclose(metrics.relmse(x, ref), np.mean((x64 - r64) ** 2 / (r64 ** 2 + 0.01)),
                               rtol=1e-5)
    np.testing.assert_allclose(metrics.mse(x, ref), np.mean((x64 - r64) ** 2), rtol=1e-5)
    tm = np.mean((_np_tonemap(x) - _np_tonemap(ref)) ** 2)
    np.testing.assert_allclose(metrics.psnr(x, ref), 10 * np.log10(1 / tm), rtol=1e-5)
    np.testing.assert_allclose(metrics.ssim(x, ref), _np_ssim(_np_tonemap(x), _np_tonemap(ref)),
                               rtol=1e-4)


def test_identical_images_and_errors(pair):
    _, ref = pair
    assert float(metrics.relmse(ref, ref)) == 0.0
    assert float(metrics.psnr(ref, ref)) == pytest.approx(100.0)
    assert float(metrics.ssim(ref, ref)) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ValueError, match="differs from reference shape"):
        metrics.mse(ref, ref[:3])


def test_metrics_are_jittable_and_differentiable(pair):
    x, ref = pair
    for fn in (metrics.relmse, metrics.mse, metrics.psnr, metrics.ssim):
        g = jax.jit(jax.grad(fn))(jnp.asarray(x), ref)
        assert np.isfinite(g).all() and np.abs(g).max() > 0, fn.__name__


def test_tonemap_range_and_png():
    x = np.array([[[-1.0, 0.0, 0.002], [0.5, 1.0, 1e6]]], np.float32)
    t = np.asarray(tonemap(x))
    np.testing.assert_allclose(t, _np_tonemap(x), rtol=1e-6, atol=1e-7)
    assert t.min() >= 0 and t.max() <= 1
    np.testing.assert_allclose(tonemap(x, exposure=1.0), _np_tonemap(2 * x), rtol=1e-6, atol=1e-7)
    y = x.copy()
    y[0, 0, 0] = np.nan
    png = to_png8(y)
    assert png.dtype == np.uint8 and png[0, 0, 0] == 0 and png[0, 1, 2] == 255
    assert np.isfinite(jax.grad(lambda v: srgb(v).sum())(jnp.array([0.0, 0.5]))).all()
