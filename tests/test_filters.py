"""jaxdenoise.filters against the NumPy float64 reference (tests/filters_reference.py), its
gradients (custom VJP vs autodiff, finite differences), limits, extremes and errors.

Images are 7x9 (non-square) so that every configuration compiles in about a second."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import filters_reference as ref
from filters_data import H, SCALAR_PARAMS, W, make, maps
from jaxdenoise import filters as F

RTOL, ATOL = 2e-4, 2e-5

# Each factor alone with the spatial Gaussian (the one that needs 'noise_std' gets it).
FACTOR_PARAMS = {
    "color": ("sigma_color",), "color_var_uniform": ("color_k", "noise_std"),
    "color_var": ("color_k",), "luminance_svgf": ("sigma_l",), "normal": ("sigma_n",),
    "depth": ("sigma_depth",), "depth_svgf": ("sigma_z",), "albedo": ("sigma_albedo",),
    "roughness": ("sigma_roughness",), "objectid": (),
}
# Every factor that can be enabled together (one colour form per call).
ALL = ("spatial", "color_var", "luminance_svgf", "normal", "depth", "depth_svgf", "albedo",
       "roughness", "objectid")
ALL_PARAMS = ("sigma_s", "color_k", "sigma_l", "sigma_n", "sigma_depth", "sigma_z",
              "sigma_albedo", "sigma_roughness")


@pytest.fixture(scope="module")
def data():
    return make(0)


def _jbf(factors, radius=1, custom_grad=True):
    """A jitted joint bilateral with the given factors: (x, guides, params) -> image."""
    return jax.jit(lambda x, g, p: F.joint_bilateral(x, g, p, radius=radius, factors=factors,
                                                     custom_grad=custom_grad))


@pytest.fixture(scope="module")
def jbf_all():
    return _jbf(ALL)


@pytest.mark.parametrize("factor", sorted(FACTOR_PARAMS))
def test_each_factor_matches_reference(data, factor):
    x, g = data
    p = {k: SCALAR_PARAMS[k] for k in ("sigma_s",) + FACTOR_PARAMS[factor]}
    got = _jbf(("spatial", factor))(x, g, p)
    want = ref.cross_filter(x, g, p, ref.dense(1), ("spatial", factor))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    # the factor must do something on this data (not a vacuous match of two blurs)
    blur = ref.cross_filter(x, g, p, ref.dense(1), ("spatial",))
    assert np.abs(want - blur).max() > 1e-3


def test_all_factors_with_per_pixel_maps_match_reference(data, jbf_all):
    x, g = data
    p = maps({k: SCALAR_PARAMS[k] for k in ALL_PARAMS})
    np.testing.assert_allclose(jbf_all(x, g, p), ref.cross_filter(x, g, p, ref.dense(1), ALL),
                               rtol=RTOL, atol=ATOL)


def test_gaussian_separable_equals_dense_reference(data):
    x, _ = data
    got = F.gaussian(x, 1.1, radius=2)
    want = ref.cross_filter(x, {}, {"sigma_s": 1.1}, ref.dense(2), ("spatial",))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


def test_bilateral_matches_reference(data):
    x, _ = data
    got = F.bilateral(x, 1.3, 0.35, radius=2)
    want = ref.cross_filter(x, {}, {"sigma_s": 1.3, "sigma_color": 0.35}, ref.dense(2),
                            ("spatial", "color"))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


def test_atrous_per_level_params_match_reference(data):
    x, g = data
    params = {"sigma_color": F.atrous_schedule(0.6, 3), "sigma_n": np.array([4.0, 8.0, 16.0]),
              "sigma_depth": 0.08}
    factors = ("color", "normal", "depth")
    got = F.atrous(x, g, params, levels=3, factors=factors)
    want = ref.atrous(x, g, {k: np.asarray(v) for k, v in params.items()}, factors, 3)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)


def test_svgf_spatial_matches_reference(data):
    x, g = data
    v = g["variance"]
    geo = {"normal": g["normal"], "depth": g["depth"]}
    got, got_v = F.svgf_spatial(x, v, geo, {"sigma_l": 2.0}, levels=2)
    p = dict(F.SVGF_DEFAULTS, sigma_l=2.0)
    want, want_v = ref.atrous(x, geo, p, ("luminance_svgf", "normal", "depth_svgf"), 2,
                              variance=v.astype(np.float64))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(got_v, want_v, rtol=RTOL, atol=1e-7)


# --- gradients -------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _grad_fn(factors, custom_grad, radius=1):
    """jit(grad) of a weighted-sum loss of the joint bilateral w.r.t. image, guides, params."""
    def loss(x, gf, ids, p):
        out = F.joint_bilateral(x, dict(gf, objectid=ids), p, radius=radius, factors=factors,
                                custom_grad=custom_grad)
        return jnp.sum(out ** 2 * jnp.arange(3.0))
    return jax.jit(jax.grad(loss, argnums=(0, 1, 3)))


def _grads(x, g, p, factors=ALL, custom_grad=True):
    g_float = {k: v for k, v in g.items() if k != "objectid"}
    return _grad_fn(factors, custom_grad)(x, g_float, g["objectid"], p)


def test_custom_vjp_equals_autodiff(data):
    """The recomputing reverse pass gives the gradients of plain autodiff, w.r.t. image, every
    guide and every per-pixel parameter map."""
    x, g = data
    p = maps({k: SCALAR_PARAMS[k] for k in ALL_PARAMS})
    a = _grads(x, g, p)
    b = _grads(x, g, p, custom_grad=False)
    for ga, gb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        scale = max(1e-3, float(np.abs(gb).max()))
        np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-4 * scale)
    assert all(float(np.abs(v).max()) > 0 for v in jax.tree.leaves(a[2]))


def test_svgf_custom_vjp_equals_autodiff(data):
    x, g = data
    geo = {"normal": g["normal"], "depth": g["depth"]}

    def loss(x, v, p, custom):
        out, var = F.svgf_spatial(x, v, geo, p, levels=2, custom_grad=custom)
        return jnp.sum(out ** 2) + 10.0 * jnp.sum(jnp.sqrt(var + 1e-6))

    p = {"sigma_l": 2.0, "sigma_n": 16.0, "sigma_z": 1.5}
    args = (x, g["variance"], p)
    a = jax.jit(jax.grad(lambda *a: loss(*a, True), argnums=(0, 1, 2)))(*args)
    b = jax.jit(jax.grad(lambda *a: loss(*a, False), argnums=(0, 1, 2)))(*args)
    for ga, gb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(ga, gb, rtol=2e-3, atol=1e-4 * max(1.0, np.abs(gb).max()))


def test_check_grads_float64():
    """Finite differences in float64: reverse mode through the custom VJP, forward mode through
    plain autodiff, w.r.t. image and (scalar and per-pixel) parameters."""
    with jax.enable_x64(True):
        x, g = make(3, 5, 6)
        x = x.astype(np.float64)
        g = {k: (v.astype(np.float64) if k != "objectid" else v) for k, v in g.items()}
        factors = ("spatial", "color", "normal", "depth", "albedo")
        p = {"sigma_s": 1.3, "sigma_color": 0.35, "sigma_n": 6.0, "sigma_depth": 0.08,
             "sigma_albedo": np.full((5, 6), 0.3)}
        p = {k: jnp.asarray(v, jnp.float64) for k, v in p.items()}
        for custom, modes in ((True, ("rev",)), (False, ("fwd",))):
            f = jax.jit(lambda x, p: F.joint_bilateral(x, g, p, radius=1, factors=factors,
                                                       custom_grad=custom))
            check_grads(f, (x, p), order=1, modes=modes, eps=1e-6, rtol=1e-5, atol=1e-6)
        sv = jax.jit(lambda x, v: F.svgf_spatial(x, v, g, {"sigma_n": 8.0}, levels=2))
        check_grads(sv, (x, g["variance"]), order=1, modes=("rev",), eps=1e-7, rtol=1e-4,
                    atol=1e-6)


def test_band_layout_defaults_cover_the_image_and_halo():
    """Bands cover the image (the last one padded); the reverse pass uses 32-row bands or
    twice its halo, the forward pass 64 rows or its halo; never more rows than the image."""
    from jaxdenoise.filters.bands import band_layout
    assert band_layout(512, 2) == (64, 8)
    assert band_layout(512, 2, reverse=True) == (32, 16)
    assert band_layout(512, 32, reverse=True) == (64, 8)
    assert band_layout(500, 2, reverse=True) == (32, 16)  # 16 * 32 >= 500
    assert band_layout(21, 2, reverse=True) == (21, 1)
    assert band_layout(21, 2, rows=8, reverse=True) == (8, 3)


def test_several_row_bands_match_reference_and_gradients(monkeypatch):
    """A 21-row image is filtered in three bands of 8 rows (the last padded with 3 rows beyond
    the image): the output matches the reference across band boundaries, and the custom reverse
    pass (whose halo contributions of adjacent bands overlap) matches plain autodiff and, in
    float64, finite differences, with per-pixel maps sliced per band."""
    from jaxdenoise.filters import bands
    layout = bands.band_layout
    monkeypatch.setattr(bands, "band_layout",
                        lambda h, pad, rows=None, reverse=False: layout(h, pad, 8))
    assert bands.band_layout(21, 2) == (8, 3)
    factors = ("spatial", "color", "normal", "depth")
    x, g = make(4, 21, 6)
    p = maps({k: SCALAR_PARAMS[k] for k in ("sigma_s", "sigma_color", "sigma_n", "sigma_depth")},
             h=21, w=6)
    got = F.joint_bilateral(x, g, p, radius=2, factors=factors)
    want = ref.cross_filter(x, g, p, ref.dense(2), factors)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)

    def loss(x, gf, p, custom):
        out = F.joint_bilateral(x, gf, p, radius=2, factors=factors, custom_grad=custom)
        return jnp.sum(out ** 2 * jnp.arange(3.0))

    gf = {k: g[k] for k in ("normal", "depth")}
    a = jax.jit(jax.grad(lambda *a: loss(*a, True), argnums=(0, 1, 2)))(x, gf, p)
    b = jax.jit(jax.grad(lambda *a: loss(*a, False), argnums=(0, 1, 2)))(x, gf, p)
    for ga, gb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-4 * max(1e-3, np.abs(gb).max()))
    with jax.enable_x64(True):
        x64 = x.astype(np.float64)
        g64 = {k: g[k].astype(np.float64) for k in ("normal", "depth")}
        p64 = {k: jnp.asarray(v, jnp.float64) for k, v in p.items()}
        f = jax.jit(lambda x, p: F.joint_bilateral(x, g64, p, radius=2, factors=factors))
        check_grads(f, (x64, p64), order=1, modes=("rev",), eps=1e-6, rtol=1e-5, atol=1e-6)


# --- limits and extremes ------------------------------------------------------------------------

def test_sigma_to_zero_is_identity_and_to_infinity_is_the_spatial_filter(data, jbf_all):
    x, g = data
    tight = {"sigma_s": 1e-6, "color_k": 1e-6, "sigma_l": 1e-6, "sigma_n": 1e6,
             "sigma_depth": 1e-6, "sigma_z": 1e-6, "sigma_albedo": 1e-6, "sigma_roughness": 1e-6}
    np.testing.assert_allclose(jbf_all(x, g, tight), x, rtol=1e-6, atol=1e-6)
    # (not color_k: Rousselle's distance is 0 for differences within the variance, by design)
    # (nor sigma_depth: the one-sided slope puts one neighbour exactly on the plane)
    for k in ("sigma_l", "sigma_albedo", "sigma_roughness"):
        only = dict({kk: 1e6 for kk in tight}, sigma_n=0.0, sigma_s=1.3)
        only[k] = 1e-6  # a single tight edge-stopping factor already gives the identity
        np.testing.assert_allclose(jbf_all(x, g, only), x, rtol=1e-6, atol=1e-6, err_msg=k)
    g_one = dict(g, objectid=np.zeros_like(g["objectid"]))
    loose = dict({k: 1e6 for k in tight}, sigma_n=0.0, sigma_s=1.3)
    want = ref.cross_filter(x, {}, {"sigma_s": 1.3}, ref.dense(1), ("spatial",))
    np.testing.assert_allclose(jbf_all(x, g_one, loose), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(F.gaussian(x, 1e-6, radius=2), x, rtol=1e-6, atol=1e-6)
    box = ref.cross_filter(x, {}, {"sigma_s": 1e12}, ref.dense(2), ("spatial",))
    np.testing.assert_allclose(F.gaussian(x, 1e6, radius=2), box, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape", [(1, 1)])
def test_tiny_images(shape):
    x, g = make(2, *shape)
    p = {k: SCALAR_PARAMS[k] for k in ALL_PARAMS}
    out = F.joint_bilateral(x, g, p, radius=2, factors=ALL)
    want = ref.cross_filter(x, g, p, ref.dense(2), ALL)
    np.testing.assert_allclose(out, want, rtol=RTOL, atol=ATOL)
    if shape == (1, 1):
        np.testing.assert_allclose(out, x)
    def loss(x, v):
        o, v = F.svgf_spatial(x, v, {"normal": g["normal"], "depth": g["depth"]}, levels=5)
        return jnp.sum(o) + jnp.sum(v), (o, v)
    grad, (o, v) = jax.jit(jax.grad(loss, argnums=(0, 1), has_aux=True))(x, g["variance"])
    assert o.shape == x.shape and v.shape == g["variance"].shape
    assert all(np.isfinite(a).all() for a in grad)


def test_vmap_over_frames(data, jbf_all):
    x, g = data
    x2, _ = make(5)
    p = {k: SCALAR_PARAMS[k] for k in ALL_PARAMS}
    batched = jax.vmap(lambda x: jbf_all(x, g, p))(np.stack([x, x2]))
    np.testing.assert_allclose(batched[1], jbf_all(x2, g, p), rtol=1e-6, atol=1e-7)


def test_inputs_not_modified(data, jbf_all):
    x, g = data
    x0, g0 = x.copy(), {k: v.copy() for k, v in g.items()}
    p = maps({k: SCALAR_PARAMS[k] for k in ALL_PARAMS})
    p0 = {k: v.copy() for k, v in p.items()}
    jbf_all(x, g, p)
    np.testing.assert_array_equal(x, x0)
    for d, d0 in ((g, g0), (p, p0)):
        for k in d0:
            np.testing.assert_array_equal(d[k], d0[k])


# --- errors ----------------------------------------------------------------------------------------

def test_clear_errors(data):
    x, g = data
    with pytest.raises(F.FilterError, match="needs guide.*normal"):
        F.joint_bilateral(x, {}, {"sigma_s": 1.0, "sigma_n": 4.0}, radius=1)
    with pytest.raises(F.FilterError, match="missing parameter 'sigma_color'"):
        F.joint_bilateral(x, g, {"sigma_s": 1.0}, radius=1, factors=("spatial", "color"))
    with pytest.raises(F.FilterError, match="scalar or an 7x9 map"):
        F.gaussian(x, np.ones((3, 3)))
    with pytest.raises(F.FilterError, match="unknown parameter 'sigma_q'"):
        F.joint_bilateral(x, g, {"sigma_q": 1.0})
    with pytest.raises(F.FilterError, match="unknown factor"):
        F.joint_bilateral(x, g, {}, factors=("colour",))
    with pytest.raises(F.FilterError, match="normal is 3x9 but the image is 7x9"):
        F.joint_bilateral(x, {"normal": g["normal"][:3]}, {"sigma_n": 1.0})
    with pytest.raises(F.FilterError, match="image must be"):
        F.gaussian(x[..., 0], 1.0)
    with pytest.raises(F.FilterError, match="has 2 levels, expected 5"):
        F.atrous(x, g, {"sigma_color": np.ones(2)})


def test_both_tap_loops_and_unrolled_levels_match_reference(data):
    """The tap loop's two forms (rows in a scan, and static slices, the default for small
    stencils on large images), forward and reverse, and the a-trous levels unrolled
    (scan=False) compute the same sums and gradients."""
    x, g = data
    p = {k: SCALAR_PARAMS[k] for k in ("sigma_s", "sigma_color", "sigma_n", "sigma_depth")}
    fs = ("spatial", "color", "normal", "depth")
    want = ref.cross_filter(x, g, p, ref.dense(1), fs)
    grads = []
    for scan in (True, False):
        got = F.joint_bilateral(x, g, p, radius=1, factors=fs, scan=scan)
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL, err_msg=f"scan={scan}")
        loss = lambda p, x: jnp.sum(F.joint_bilateral(x, g, p, radius=1, factors=fs,
                                                      scan=scan) ** 2)
        grads.append(jax.jit(jax.grad(loss, argnums=(0, 1)))(p, x))
    np.testing.assert_allclose(grads[0][1], grads[1][1], rtol=1e-4, atol=1e-6)
    for k in p:
        np.testing.assert_allclose(grads[0][0][k], grads[1][0][k], rtol=1e-4, err_msg=k)
    ap = {"sigma_color": np.array([0.6, 0.3]), "sigma_n": 8.0, "sigma_depth": 0.08}
    got = F.atrous(x, g, ap, levels=2, factors=("color", "normal", "depth"), scan=False)
    want = ref.atrous(x, g, ap, ("color", "normal", "depth"), 2)
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)
    grad = jax.grad(lambda x: jnp.sum(F.atrous(x, g, ap, levels=2, scan=False,
                                               factors=("color", "normal", "depth")) ** 2))
    grad_scan = jax.grad(lambda x: jnp.sum(F.atrous(x, g, ap, levels=2,
                                                    factors=("color", "normal", "depth")) ** 2))
    np.testing.assert_allclose(jax.jit(grad)(x), jax.jit(grad_scan)(x), rtol=1e-4, atol=1e-6)


def test_half_precision_input_is_filtered_in_float32():
    """float16 buffers (an EXR's HALF channels) are promoted, not a dtype error in the tap loop;
    values above float16's range in the weights stay finite."""
    rng = np.random.default_rng(5)
    img = (rng.random((6, 5, 3)) * 6e4).astype(np.float16)
    nrm = np.tile(np.array([0, 0, 1], np.float16), (6, 5, 1))
    params = {"sigma_s": 1.0, "sigma_color": 0.5, "sigma_n": 64.0}
    out = F.joint_bilateral(img, {"normal": nrm}, params, radius=1)
    want = F.joint_bilateral(img.astype(np.float32), {"normal": nrm.astype(np.float32)}, params,
                             radius=1)
    assert out.dtype == jnp.float32 and np.isfinite(np.asarray(out)).all()
    np.testing.assert_allclose(np.asarray(out), np.asarray(want), rtol=1e-6)


def test_fusion_probe_one_fusion_form_is_the_library_filter():
    """studies.fusion_probe times a one-expression joint bilateral against the library's: it
    must be the same filter (a non-square image, so that rows and columns are not confused)."""
    from studies.fusion_probe import one_fusion_jbf
    x, g = make(5, 12, 9)
    p = {k: jnp.float32(SCALAR_PARAMS[k]) for k in ("sigma_s", "sigma_color", "sigma_depth")}
    p["sigma_n"] = jnp.float32(32.0)
    gf = {k: g[k] for k in ("normal", "depth")}
    want = F.joint_bilateral(x, gf, p, radius=2, factors=("spatial", "color", "normal", "depth"))
    np.testing.assert_allclose(one_fusion_jbf(x, gf, p), want, rtol=1e-5, atol=1e-6)
    squared = one_fusion_jbf(x, gf, p, squarings=5, border=False)
    np.testing.assert_allclose(squared, want, rtol=1e-4, atol=1e-5)


def test_disc_window_matches_reference_in_scan_and_unrolled_forms():
    """window='disc' keeps the offsets with dy^2 + dx^2 <= r^2 (OpenCV's footprint). At r = 3
    its rows fall into several dx patterns (widths 7, 5 and 1), each its own scan: the scanned
    and unrolled forms match the NumPy reference, and the custom reverse pass matches autodiff."""
    taps = F.dense_taps(3, window="disc")
    assert len(taps) + 1 == 29 and len(F.dense_taps(2, window="disc")) + 1 == 13
    assert len(F.dense_taps(10, window="disc")) + 1 == 317
    assert all(t.dy ** 2 + t.dx ** 2 <= 9 for t in taps) and set(taps) <= set(F.dense_taps(3))
    factors = ("spatial", "color", "normal", "depth")
    x, g = make(6, 11, 8)
    gf = {k: g[k] for k in ("normal", "depth")}
    p = {k: SCALAR_PARAMS[k] for k in ("sigma_s", "sigma_color", "sigma_n", "sigma_depth")}
    disc = [(dy, dx) for dy, dx in ref.dense(3) if dy * dy + dx * dx <= 9]
    want = ref.cross_filter(x, g, p, disc, factors)
    for scan in (True, False):
        got = jax.jit(lambda x, scan=scan: F.joint_bilateral(x, gf, p, radius=3, window="disc",
                                                             factors=factors, scan=scan))(x)
        np.testing.assert_allclose(got, want, rtol=RTOL, atol=ATOL)

    def loss(x, p, custom):
        out = F.joint_bilateral(x, gf, p, radius=3, window="disc", factors=factors,
                                custom_grad=custom, scan=True)
        return jnp.sum(out ** 2 * jnp.arange(3.0))

    pj = {k: jnp.float32(v) for k, v in p.items()}
    a = jax.jit(jax.grad(lambda *a: loss(*a, True), argnums=(0, 1)))(x, pj)
    b = jax.jit(jax.grad(lambda *a: loss(*a, False), argnums=(0, 1)))(x, pj)
    for ga, gb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(ga, gb, rtol=1e-3, atol=1e-4 * max(1e-3, np.abs(gb).max()))
    with pytest.raises(F.FilterError, match="window"):
        F.dense_taps(2, window="circle")
