"""Outlier (firefly) clamping: what it clamps, what it keeps, locality, and the front door's
variance estimate of a frame whose denoiser clamps."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import api
from jaxdenoise.outliers import clamp_outliers, outlier_scale


def _grey(h=12, w=15, seed=0):
    rng = np.random.default_rng(seed)
    return np.float32(rng.uniform(0.4, 0.6, (h, w, 3)))


LUM = np.float32([0.2126, 0.7152, 0.0722])


def test_a_firefly_is_clamped_to_k_times_its_ring_mean():
    img = _grey()
    img[5, 7] = 300.0
    out, _ = clamp_outliers(jnp.asarray(img), 16.0, 3)
    out = np.asarray(out)
    y = img @ LUM
    ring = y[2:9, 4:11].sum() - y[4:7, 6:9].sum()  # the 7 x 7 window without the 3 x 3 core
    assert out[5, 7] @ LUM == pytest.approx(16 * ring / 40, rel=1e-5)
    np.testing.assert_allclose(out[5, 7] / out[5, 7].sum(), img[5, 7] / img[5, 7].sum(),
                               rtol=1e-6)  # the colour's hue is kept
    others = np.ones(img.shape[:2], bool)
    others[5, 7] = False
    np.testing.assert_array_equal(out[others], img[others])


def test_a_pair_of_fireflies_is_clamped_where_each_would_hide_the_other():
    """Two bright paths through neighbouring pixels at 1 spp (as in a Mitsuba render of glass
    at the image's border, where a mean over the whole window let both through)."""
    img = _grey(10, 12)
    img[4, 11], img[5, 11] = 214.0, 121.0  # at the border: the window is cut to 7 x 4
    out = np.asarray(clamp_outliers(jnp.asarray(img), 64.0, 3)[0])
    y = img @ LUM
    for r in (4, 5):
        ring = y[r - 3:r + 4, 8:12].sum() - y[r - 1:r + 2, 10:12].sum()
        assert out[r, 11] @ LUM == pytest.approx(64 * ring / 22, rel=1e-5)


def test_bright_areas_and_clean_images_are_kept_and_the_input_not_modified():
    img = _grey()
    img[4:6, 6:8] = 300.0  # a 2 x 2 highlight: each pixel has three bright neighbours
    before = img.copy()
    out, _ = clamp_outliers(jnp.asarray(img), 64.0, 3)
    np.testing.assert_array_equal(np.asarray(out), img)
    np.testing.assert_array_equal(img, before)
    lamp = _grey()
    lamp[3:6, 5:8] = 300.0  # a lamp 3 pixels wide: every pixel has three or more bright ones
    lamp[9, 2:10] = 300.0  # a highlight along a rod: two bright neighbours each
    np.testing.assert_array_equal(np.asarray(clamp_outliers(jnp.asarray(lamp), 64.0, 3)[0]), lamp)
    one = np.float32([[[5.0, 1.0, 2.0]]])  # a single pixel has no neighbours to be judged by
    np.testing.assert_array_equal(np.asarray(clamp_outliers(jnp.asarray(one), 2.0, 3)[0]), one)


def test_clamp_is_relative_and_local_and_scales_the_variance_by_the_square():
    img = _grey(20, 17)
    img[9, 3] = img[2, 15] = 500.0
    var = np.float32(np.full(img.shape[:2] + (1,), 0.5))
    out, v = clamp_outliers(jnp.asarray(img), 16.0, 3, jnp.asarray(var))
    s = np.asarray(outlier_scale(jnp.asarray(img), 16.0, 3))
    assert s.min() < 0.1
    np.testing.assert_allclose(np.asarray(v), var * s * s, rtol=1e-6)
    big, _ = clamp_outliers(jnp.asarray(img * 1e3), 16.0, 3)
    np.testing.assert_allclose(np.asarray(big), np.asarray(out) * 1e3, rtol=1e-5)
    crop = np.asarray(clamp_outliers(jnp.asarray(img[4:18, 0:12]), 16.0, 3)[0])
    np.testing.assert_array_equal(crop[3:-3, :-3], np.asarray(out)[7:15, 0:9])  # border cut


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="k > 0"):
        outlier_scale(jnp.ones((4, 4, 3)), 0.0, 3)
    with pytest.raises(ValueError, match="radius"):
        outlier_scale(jnp.ones((4, 4, 3)), 4.0, 0)


def test_front_door_estimates_the_variance_of_the_clamped_frame():
    """A file without variance: the estimate that KPCN gets is of the frame it filters, so a
    firefly it clamps does not leave a high variance around itself."""
    from jaxdenoise.frame import Frame
    from jaxdenoise.kpcn import model as M
    from jaxdenoise.kpcn.inputs import N_FEATURES
    from jaxdenoise.kpcn.network import KPCNConfig

    h, w = 24, 26  # big enough to run by tiles of 4 (tiles.plan)
    color = _grey(h, w)
    color[6, 6] = 400.0
    frame = Frame(color=color, albedo=np.full((h, w, 3), 0.5, np.float32),
                  normal=np.broadcast_to(np.float32([0, 0, 1]), (h, w, 3)).copy(),
                  depth=np.full((h, w, 1), 2.0, np.float32))
    cfg = KPCNConfig(N_FEATURES, width=4, dilations=(1,), k=3, levels=1)
    import jax
    plain = M.new_model(jax.random.PRNGKey(0), cfg)
    clamping = plain.replace(config=dataclasses.replace(cfg, outlier_clamp=16.0))
    v_plain = api.complete(frame, plain)[0].variance
    v_clamp = api.complete(frame, clamping)[0].variance
    assert v_plain[5, 6, 0] > 100 * v_clamp[5, 6, 0]
    assert clamping.conditioning_reach == M.OUTLIER_RADIUS and plain.conditioning_reach == 0
    assert clamping.reach == plain.reach + M.OUTLIER_RADIUS
    from jaxdenoise import tiles
    assert tiles.plan(clamping, (h, w), 4)[0] is not None
    v_tiled = api.complete(frame, clamping, tile=4)[0].variance  # halo: the clamp's window
    np.testing.assert_allclose(v_tiled, v_clamp, rtol=1e-5, atol=1e-7)
