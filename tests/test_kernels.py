"""The fused CPU kernels (jaxdenoise/kernels) against the XLA path of the same weighted sums.

Each case runs a filter twice, with the kernels and with ``JAXDENOISE_KERNELS=0`` (read at
trace time, so each run traces afresh); forward within 1e-5 and gradients (w.r.t. the
parameters, the image and the float guides) within 1e-4, relative to the largest magnitude.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import classical
from jaxdenoise import filters as F
from jaxdenoise import kernels
from jaxdenoise.filters.core import Plan, weighted_sum, xla_primal
from jaxdenoise.filters.factors import FACTORS, FilterError, LogWeight
from jaxdenoise.fit.forward import without_custom_vjp
from jaxdenoise.frame import Frame
from jaxdenoise.kpcn import apply as A

from filters_data import SCALAR_PARAMS, make, maps

pytestmark = pytest.mark.skipif(kernels.kernel_path() != "ffi",
                                reason=f"kernels not loaded: {kernels.kernel_path()}")

# factor -> the parameters it reads (color_var_uniform: noise_std too)
FACTOR_PARAMS = {n: FACTORS[n].params for n in FACTORS}
FLOAT_GUIDES = ("normal", "depth", "variance", "albedo", "roughness")


def traced(fn):
    """jit of a fresh wrapper: JAX caches traces per function, and the path is chosen at
    trace time."""
    return jax.jit(lambda *a: fn(*a))


def _on_path(monkeypatch, kernel, fn, *args):
    monkeypatch.setenv(kernels.ENV_DISABLE, "1" if kernel else "0")
    text = traced(fn).lower(*args).as_text()
    assert ("jaxdenoise_weighted_sum" in text) == kernel
    return traced(fn)(*args)


def both(monkeypatch, fn, *args):
    """fn(*args) on the kernel path and on the XLA path (each checked in its HLO)."""
    return _on_path(monkeypatch, True, fn, *args), _on_path(monkeypatch, False, fn, *args)


def close(a, b, tol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        assert np.all(np.isfinite(x)), "kernel result not finite"
        scale = max(np.max(np.abs(y)), 1e-30)
        np.testing.assert_allclose(x, y, rtol=tol, atol=tol * scale)


def close_fwd_and_grad(a, b):
    """Two (output, gradients) results of ``fwd_and_grad`` agree: the output within 1e-5 and
    the gradients within 1e-4, relative to their largest value."""
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)


def _loss(filter_fn):
    """(params, x, float guides, other guides) -> a scalar loss of the filter's output."""
    def loss(params, x, fg, other):
        out = filter_fn(x, {**fg, **other}, params)
        out = out[0] if isinstance(out, tuple) else out
        weights = jnp.resize(jnp.array([0.3, -0.5, 0.2]), out.shape[-1])  # one per channel
        return jnp.sum(jnp.sin(3 * out) * weights)
    return loss


def _split(guides):
    fg = {k: v for k, v in guides.items() if k in FLOAT_GUIDES}
    return fg, {k: v for k, v in guides.items() if k not in FLOAT_GUIDES}


def fwd_and_grad(filter_fn):
    """(x, guides, params) -> (output, gradient w.r.t. params, image and float guides)."""
    loss = _loss(filter_fn)

    def loss_out(*args):
        out = filter_fn(args[1], {**args[2], **args[3]}, args[0])
        return loss(*args), out

    def run(x, guides, params):
        """The output as the forward pass of the reverse mode computes it (the kernels run
        there, as in an undifferentiated call's primal: ``test_inference_primal_*``)."""
        fg, other = _split(guides)
        (_, out), grads = jax.value_and_grad(loss_out, argnums=(0, 1, 2), has_aux=True)(
            params, x, fg, other)
        return out, grads
    return run


def grad_of_some(filter_fn, argnums):
    """(x, guides, params) -> the gradient of ``fwd_and_grad``'s loss w.r.t. some of (params,
    image): the guides carry no derivative, so the reverse kernels skip their cotangents (and,
    with the parameters alone, the image's)."""
    grad = jax.grad(_loss(filter_fn), argnums=argnums)
    return lambda x, guides, params: grad(params, x, *_split(guides))


def close_to_some(some, every, argnums):
    """``grad_of_some``'s result equals those parts of ``fwd_and_grad``'s (every cotangent
    computed, which the other tests hold to the XLA path), within the gradients' tolerance:
    the rows that skip cotangents are compiled apart and round differently, and a
    parameter's cotangent can be a sum that cancels (a-trous's sigma_n below: about 0.01 per
    level, 5e-4 in all), whose relative error then reaches a few 1e-5."""
    close(some, [every[1][i] for i in argnums], 1e-4)


def guides_for(factor, guides):
    need = set(FACTORS[factor].guides) - {"color"}
    return {k: v for k, v in guides.items() if k in need}


# Scalar coefficients reach the kernels as planes too (and their cotangents are summed in
# Python), so every factor runs per pixel; the other tests use scalars.
@pytest.mark.parametrize("per_pixel", [True])
@pytest.mark.parametrize("factor", sorted(FACTORS))
def test_each_factor(monkeypatch, factor, per_pixel):
    x, guides = make(0, 9, 13)
    guides["tap_logits"] = np.moveaxis(_logits(0, 1, 25, 9, 13)[0], 0, -1)  # (H, W, 25)
    names = ("sigma_s",) + tuple(p for p in FACTOR_PARAMS[factor] if p != "sigma_s")
    params = {k: SCALAR_PARAMS[k] for k in names}
    if per_pixel:
        params = maps(params, h=9, w=13)
    factors = ("spatial",) + (() if factor == "spatial" else (factor,))
    run = fwd_and_grad(lambda x, g, p: F.cross_filter(x, g, p, taps=F.dense_taps(2),
                                                      factors=factors, variance=g.get("variance")))
    a, b = both(monkeypatch, run, x, guides_for(factor, guides), params)
    close_fwd_and_grad(a, b)


# the disc of radius 3 and the square of radius 6 run with the slow tests (the suite's budget)
@pytest.mark.parametrize("window,radius,hw", [
    ("square", 3, (6, 37)), pytest.param("disc", 3, (11, 8), marks=pytest.mark.slow),
    pytest.param("square", 6, (5, 4), marks=pytest.mark.slow), ("disc", 1, (1, 1)),
    ("square", 2, (1, 7))])
def test_windows_and_borders(monkeypatch, window, radius, hw):
    """Square and disc windows, windows larger than the image, 1x1 and one-row images, and rows
    of 37 pixels: two whole 16-pixel blocks per tap and a last block that overlaps them."""
    x, guides = make(1, *hw)
    g = {k: guides[k] for k in ("normal", "depth")}
    p = {"sigma_s": 2.0, "sigma_color": 0.4, "sigma_n": 4.0, "sigma_depth": 0.1}
    if hw == (6, 37):  # one scalar and one per-pixel coefficient in the same call
        p["sigma_color"] = maps({"sigma_color": 0.4}, h=6, w=37)["sigma_color"]
    run = fwd_and_grad(lambda x, g, p: F.joint_bilateral(x, g, p, radius=radius, window=window))
    a, b = both(monkeypatch, run, x, g, p)
    close_fwd_and_grad(a, b)


def test_atrous_dilation(monkeypatch):
    """Four a-trous levels (steps 1..8, a traced dilation in one scanned body), per-level
    sigmas, on an image smaller than the widest reach."""
    x, guides = make(2, 12, 10)
    g = {k: guides[k] for k in ("normal", "depth", "objectid")}
    p = {"sigma_color": F.atrous_schedule(0.5, 4), "sigma_n": 8.0, "sigma_depth": 0.1}
    run = fwd_and_grad(lambda x, g, p: F.atrous(x, g, p, levels=4))
    a, b = both(monkeypatch, run, x, g, p)
    close_fwd_and_grad(a, b)


def test_atrous_dilation_on_rows_of_blocks(monkeypatch):
    """Four a-trous levels on rows of 40 pixels: at steps 4 and 8 the taps reach 8 and 16
    pixels, so the blocks at a row's ends hold lanes outside some taps' spans and, at step 8,
    taps that reach none of a block's pixels."""
    x, guides = make(5, 4, 40)
    g = {k: guides[k] for k in ("normal", "depth")}
    p = {"sigma_color": F.atrous_schedule(0.5, 4), "sigma_n": 8.0, "sigma_depth": 0.1}
    run = fwd_and_grad(lambda x, g, p: F.atrous(x, g, p, levels=4))
    a, b = both(monkeypatch, run, x, g, p)
    close_fwd_and_grad(a, b)


def test_svgf_variance(monkeypatch):
    """SVGF's spatial filter: the variance filtered with squared weights, and fed back; rows
    wider than one block of pixels."""
    x, guides = make(3, 5, 37)
    g = {k: guides[k] for k in ("normal", "depth")}
    var = guides["variance"]
    run = fwd_and_grad(lambda x, g, p: F.svgf_spatial(x, var, g, p, levels=3))
    a, b = both(monkeypatch, run, x, g, {"sigma_l": 4.0, "sigma_n": 16.0, "sigma_z": 1.0})
    close_fwd_and_grad(a, b)


def test_vmap_batch(monkeypatch):
    """vmap over frames (the kernels see a leading batch dimension) equals frame by frame."""
    frames = [make(s, 6, 9) for s in range(3)]
    xs = jnp.stack([f[0] for f in frames])
    normals = jnp.stack([f[1]["normal"] for f in frames])
    p = {"sigma_s": 2.0, "sigma_color": 0.3, "sigma_n": 4.0}
    fn = lambda x, n, p: F.joint_bilateral(x, {"normal": n}, p, radius=2)
    loss = lambda p, x, n: jnp.sum(jnp.sin(fn(x, n, p)))
    batched = traced(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1)), (None, 0, 0)))
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    assert "jaxdenoise_weighted_sum" in batched.lower(p, xs, normals).as_text()
    got = batched(p, xs, normals)
    for i in range(3):
        want = jax.value_and_grad(loss, argnums=(0, 1))(p, xs[i], normals[i])
        close(jax.tree.map(lambda a: a[i], got), want, 1e-5)


def test_float16_inputs(monkeypatch):
    x, guides = make(4, 7, 9)
    g = {"normal": guides["normal"].astype(np.float16), "depth": guides["depth"]}
    p = {"sigma_s": 1.5, "sigma_color": 0.3, "sigma_n": 4.0, "sigma_depth": 0.1}
    run = fwd_and_grad(lambda x, g, p: F.joint_bilateral(x, g, p, radius=2))
    a, b = both(monkeypatch, run, x.astype(np.float16), g, p)
    assert a[0].dtype == jnp.float32
    close(a[0], b[0], 1e-5)


@pytest.mark.parametrize("sigma", [1e-6, 1e6])
def test_extreme_sigmas_and_radiance(monkeypatch, sigma):
    """Sigmas 1e-6 and 1e6 and radiance up to 1e6: finite outputs and gradients that match."""
    x, guides = make(5, 8, 8)
    x = x * np.float32(1e6) ** np.random.default_rng(0).random(x.shape).astype(np.float32)
    g = {k: guides[k] for k in ("normal", "depth")}
    p = {k: sigma for k in ("sigma_s", "sigma_color", "sigma_depth")}
    p["sigma_n"] = min(sigma, 1e3)
    run = fwd_and_grad(lambda x, g, p: F.joint_bilateral(x, g, p, radius=2))
    a, b = both(monkeypatch, run, x, g, p)
    close(a[0], b[0], 1e-5)
    for leaf in jax.tree.leaves(a[1]):
        assert np.all(np.isfinite(leaf))


def test_fallback_when_disabled(monkeypatch):
    """JAXDENOISE_KERNELS=0: kernel_path says so and no custom call is emitted."""
    x, guides = make(6, 5, 6)
    fn = jax.grad(lambda x: F.joint_bilateral(x, {"normal": guides["normal"]},
                                              {"sigma_s": 1.0, "sigma_n": 2.0}, radius=1).sum())
    monkeypatch.setenv(kernels.ENV_DISABLE, "0")
    assert kernels.kernel_path().startswith("xla")
    assert "jaxdenoise_weighted_sum" not in traced(fn).lower(x).as_text()
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    assert F.kernel_path() == "ffi"


@pytest.mark.parametrize("which", ["jbf", "atrous", "svgf"])
def test_generic_rows_match_fused(monkeypatch, which):
    """The fused rows (common factor lists) against the generic rows of the same kernel
    (JAXDENOISE_KERNEL_FUSED=0, read at every call), forward and gradients; and both when
    only some inputs are differentiated (the rows that skip the other cotangents)."""
    x, guides = make(7, 11, 9)
    g = {k: guides[k] for k in ("normal", "depth")}
    if which == "jbf":
        p = {"sigma_s": 2.0, "sigma_color": 0.4, "sigma_n": 4.0, "sigma_depth": 0.1}
        fn = lambda x, g, p: F.joint_bilateral(x, g, p, radius=2)
    elif which == "atrous":
        p = {"sigma_color": 0.5, "sigma_n": 8.0, "sigma_depth": 0.1}
        fn = lambda x, g, p: F.atrous(x, {**g, "objectid": guides["objectid"]}, p, levels=3)
    else:
        p = {"sigma_l": 4.0, "sigma_n": 16.0, "sigma_z": 1.0}
        fn = lambda x, g, p: F.svgf_spatial(x, guides["variance"], g, p, levels=3)
    # the parameters (the joint bilateral's fit); and the image (its own colour guide)
    argsets = [(0,), (0, 1)] if which == "jbf" else [(0, 1)]
    run = traced(fwd_and_grad(fn))
    some = [traced(grad_of_some(fn, argnums)) for argnums in argsets]
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    fused, fused_some = run(x, g, p), [f(x, g, p) for f in some]
    monkeypatch.setenv("JAXDENOISE_KERNEL_FUSED", "0")
    generic, generic_some = run(x, g, p), [f(x, g, p) for f in some]
    close_fwd_and_grad(fused, generic)
    for argnums, f, gen in zip(argsets, fused_some, generic_some):
        close_to_some(f, fused, argnums)
        close_to_some(gen, fused, argnums)


def test_flat_guides_ties(monkeypatch):
    """Identical unit normals (n . n = 1, the clip's bound) and equal depths and colours: JAX
    takes one half of the derivative at such ties; the kernels must too."""
    x, guides = make(8, 7, 8)
    x[:, :4] = 0.5
    n = np.zeros((7, 8, 3), np.float32)
    n[..., 2] = 1.0
    g = {"normal": n, "depth": np.full((7, 8, 1), 2.0, np.float32)}
    p = {"sigma_s": 1.5, "sigma_color": 0.3, "sigma_n": 4.0, "sigma_depth": 0.1}
    run = fwd_and_grad(lambda x, g, p: F.joint_bilateral(x, g, p, radius=1))
    a, b = both(monkeypatch, run, x, g, p)
    close_fwd_and_grad(a, b)


# -- tap logits (KPCN's predicted kernels) ---------------------------------------------------

def _logits(seed, levels, kk, h, w):
    """Bounded logits with a quarter of them exactly at +-LOGIT_BOUND."""
    rng = np.random.default_rng(seed)
    z = np.asarray(A.bound_logits(jnp.asarray(8.0 * rng.normal(size=(levels, kk, h, w)),
                                              jnp.float32)))
    at_bound = rng.random(z.shape) < 0.25
    return np.where(at_bound, np.sign(z) * A.LOGIT_BOUND, z).astype(np.float32)


def _tap_logit_sum(k, dilation, guided):
    """(x, guides, params) -> one weighted sum of ``kpcn.apply.kernel_plan``: the factor
    "tap_logits" (params["z"], (k*k, H, W)) and, guided, the colour factor's squared distance
    on normal, depth and log luminance ("color@..."), coefficients params["a"] (3, H, W)."""
    def fn(x, g, p):
        planes = lambda a: jnp.moveaxis(a, -1, 0)
        coefs, qf = {"tap_logits": ()}, {}
        if guided:
            qf = {"normal": planes(g["normal"]), "depth": planes(g["depth"]),
                  "lum": jnp.log1p(planes(x)[:1])}
            coefs.update({t: (p["a"][i],) for i, t in enumerate(A.GUIDE_TERMS)})
        plan = A.kernel_plan(k, dilation, guided=guided)
        return weighted_sum(plan, planes(x), None, coefs, {"tap_logits": p["z"]}, qf)[0]
    return fn


# Four cases cover k 3 and 5, dilations 1, 2 and 4, a 1x1 and non-square images, guided or
# not; the other four run with the slow tests (each case compiles both paths twice).
_SLOW = pytest.mark.slow


@pytest.mark.parametrize("k,dilation,hw,guided", [
    pytest.param(3, 1, (9, 13), True, marks=_SLOW), (3, 2, (1, 1), True), (3, 4, (7, 5), False),
    pytest.param(3, 2, (6, 10), False, marks=_SLOW), (5, 1, (11, 8), True), (5, 2, (4, 37), False),
    pytest.param(5, 4, (10, 12), True, marks=_SLOW), pytest.param(5, 1, (1, 6), True, marks=_SLOW)])
def test_tap_logits(monkeypatch, k, dilation, hw, guided):
    """The tap-logit factor (and the guide terms) on the kernels against XLA: dilations up to
    beyond the image, 1x1 and one-row images, logits at +-LOGIT_BOUND; the output and the
    gradients w.r.t. the logits, the guide coefficients, the image and the guides."""
    h, w = hw
    x, guides = make(9, h, w)
    g = {k_: guides[k_] for k_ in ("normal", "depth")}
    rng = np.random.default_rng(1)
    p = {"z": _logits(2, 1, k * k, h, w)[0], "a": rng.random((3, h, w)).astype(np.float32)}
    run = fwd_and_grad(_tap_logit_sum(k, dilation, guided))
    a, b = both(monkeypatch, run, x, g, p)
    close_fwd_and_grad(a, b)


def test_tap_logits_generic_rows_match_fused(monkeypatch):
    """KPCN's fused rows (3 channels, guided and not) against the generic rows."""
    x, guides = make(10, 10, 11)
    g = {k_: guides[k_] for k_ in ("normal", "depth")}
    p = {"z": _logits(3, 1, 25, 10, 11)[0], "a": np.full((3, 10, 11), 0.7, np.float32)}
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    for guided in (False, True):
        run = traced(fwd_and_grad(_tap_logit_sum(5, 2, guided)))
        some = traced(grad_of_some(_tap_logit_sum(5, 2, guided), (0,)))  # training's
        monkeypatch.delenv("JAXDENOISE_KERNEL_FUSED", raising=False)
        fused, fused_some = run(x, g, p), some(x, g, p)
        monkeypatch.setenv("JAXDENOISE_KERNEL_FUSED", "0")
        generic, generic_some = run(x, g, p), some(x, g, p)
        close_fwd_and_grad(fused, generic)
        close_to_some(fused_some, fused, (0,))
        close_to_some(generic_some, fused, (0,))


@pytest.mark.parametrize("guided", [pytest.param(False, marks=pytest.mark.slow), True])
def test_kpcn_apply_kernels_on_both_paths(monkeypatch, guided):
    """KPCN's whole kernel application (2 levels of 5x5, dilated 1 and 2) on the kernels
    equals the XLA path, undifferentiated and its gradients; guided on 6 channels, as the
    blend filters the light demodulated and as rendered together."""
    h, w = 13, 17
    x, guides = make(11, h, w)
    if guided:
        x = np.concatenate([x, 0.5 * x[..., ::-1]], -1)
    g = {"normal": guides["normal"], "depth": np.log(guides["depth"])}
    rng = np.random.default_rng(4)
    p = {"z": _logits(5, 2, 25, h, w), "bw": (3 * rng.random((2, 3, h, w))).astype(np.float32)}
    fn = lambda x, g, p: A.apply_kernels(x, p["z"], 5, bandwidths=p["bw"] if guided else None,
                                         guides=g if guided else None)
    a, b = both(monkeypatch, fn, x, g, p)  # undifferentiated: the primal
    close(a, b, 1e-5)
    a, b = both(monkeypatch, fwd_and_grad(fn), x, g, p)
    close_fwd_and_grad(a, b)


def test_tap_logits_check_their_inputs():
    x = jnp.zeros((3, 4, 5))
    plan = A.kernel_plan(3)
    with pytest.raises(FilterError, match=r"\(9, H, W\)"):
        weighted_sum(plan, x, None, {"tap_logits": ()}, {"tap_logits": jnp.zeros((8, 4, 5))}, {})
    one_sided = Plan((F.Tap(0, 1), F.Tap(0, 2)), LogWeight(("tap_logits",)), (0, 2))
    with pytest.raises(FilterError, match="middle"):
        weighted_sum(one_sided, x, None, {"tap_logits": ()}, {"tap_logits": jnp.zeros((3, 4, 5))},
                     {})
    spatial_on = Plan(F.dense_taps(1), LogWeight(("spatial@normal",)), (1, 1))
    with pytest.raises(FilterError, match="compare one feature"):
        weighted_sum(spatial_on, x, None, {"spatial@normal": (1.0,)}, {}, {"normal": x})
    color_on = Plan(F.dense_taps(1), LogWeight(("color@normal",)), (1, 1))
    with pytest.raises(FilterError, match="'normal', which is not given"):
        weighted_sum(color_on, x, None, {"color@normal": (1.0,)}, {}, {"depth": x})


def test_factor_on_another_feature(monkeypatch):
    """"color@albedo" (the colour factor's formula on the albedo) is the albedo factor, on
    both paths."""
    x, guides = make(12, 8, 9)
    alb = jnp.moveaxis(guides["albedo"], -1, 0)
    c = jnp.float32(2.5)

    def fn(x, term):
        plan = Plan(F.dense_taps(2), LogWeight(("spatial", term)), (2, 2))
        return weighted_sum(plan, jnp.moveaxis(x, -1, 0), None,
                            {"spatial": (jnp.float32(0.3),), term: (c,)}, {}, {"albedo": alb})[0]
    for kernel in (True, False):
        monkeypatch.setenv(kernels.ENV_DISABLE, "1" if kernel else "0")
        close(traced(lambda x: fn(x, "color@albedo"))(x), traced(lambda x: fn(x, "albedo"))(x),
              1e-6)


# -- the kernels in the primal (inference) ----------------------------------------------------

def test_inference_primal_uses_the_kernel(monkeypatch):
    """An undifferentiated call (a classical denoiser's __call__, KPCN's kernels) runs the
    kernels' forward pass; traced inside ``xla_primal`` it stays on XLA; both give the same."""
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    x, guides = make(13, 12, 10)
    frame = Frame(x, albedo=np.full_like(x, 0.5), normal=guides["normal"],
                  depth=guides["depth"])
    for d in (classical.ATrous(), classical.JointBilateral()):
        fn = lambda f, d=d: d(f).color
        text = traced(fn).lower(frame).as_text()
        assert "jaxdenoise_weighted_sum_fwd" in text and "_bwd" not in text
        with xla_primal():
            xla = traced(fn)
            assert "jaxdenoise_weighted_sum" not in xla.lower(frame).as_text()
            want = xla(frame)
        close(traced(fn)(frame), want, 1e-5)


def test_forward_mode_through_fit_forward_with_the_kernels(monkeypatch):
    """fit.forward's forward mode (the primal inlined, traced inside ``xla_primal``) works
    while undifferentiated calls of the same filter run the kernels, and its Jacobian equals
    the reverse-mode one (whose passes run the kernels)."""
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    x, guides = make(14, 8, 9)
    g = {k_: guides[k_] for k_ in ("normal", "depth")}
    f = lambda s: F.atrous(x, g, {"sigma_color": s[0], "sigma_n": s[1], "sigma_depth": s[2]},
                           levels=2)
    s = jnp.array([0.6, 8.0, 0.1])
    assert "jaxdenoise_weighted_sum_fwd" in traced(f).lower(s).as_text()
    fwd = traced(jax.jacfwd(without_custom_vjp(f)))(s)
    rev = traced(jax.jacrev(f))(s)
    close(fwd, rev, 1e-4)
    primal, tangent = jax.jvp(without_custom_vjp(f), (s,), (jnp.array([1.0, 0.0, 0.0]),))
    close(primal, traced(f)(s), 1e-5)
    close(tangent, rev[..., 0], 1e-4)
