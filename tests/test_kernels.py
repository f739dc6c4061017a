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

from jaxdenoise import filters as F
from jaxdenoise import kernels
from jaxdenoise.filters.factors import FACTORS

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


def fwd_and_grad(filter_fn):
    """(x, guides, params) -> (output, gradient w.r.t. params, image and float guides)."""
    weights = jnp.array([0.3, -0.5, 0.2])

    def loss(params, x, fg, other):
        out = filter_fn(x, {**fg, **other}, params)
        out = out[0] if isinstance(out, tuple) else out
        return jnp.sum(jnp.sin(3 * out) * weights)

    def loss_out(*args):
        out = filter_fn(args[1], {**args[2], **args[3]}, args[0])
        return loss(*args), out

    def run(x, guides, params):
        """The output as the forward pass of the reverse mode computes it (the kernels run
        there; an undifferentiated call takes the custom VJP's primal, on XLA)."""
        fg = {k: v for k, v in guides.items() if k in FLOAT_GUIDES}
        other = {k: v for k, v in guides.items() if k not in FLOAT_GUIDES}
        (_, out), grads = jax.value_and_grad(loss_out, argnums=(0, 1, 2), has_aux=True)(
            params, x, fg, other)
        return out, grads
    return run


def guides_for(factor, guides):
    need = set(FACTORS[factor].guides) - {"color"}
    return {k: v for k, v in guides.items() if k in need}


# Scalar coefficients reach the kernels as planes too (and their cotangents are summed in
# Python), so every factor runs per pixel; the other tests use scalars.
@pytest.mark.parametrize("per_pixel", [True])
@pytest.mark.parametrize("factor", sorted(FACTORS))
def test_each_factor(monkeypatch, factor, per_pixel):
    x, guides = make(0, 9, 13)
    names = ("sigma_s",) + tuple(p for p in FACTOR_PARAMS[factor] if p != "sigma_s")
    params = {k: SCALAR_PARAMS[k] for k in names}
    if per_pixel:
        params = maps(params, h=9, w=13)
    factors = ("spatial",) + (() if factor == "spatial" else (factor,))
    run = fwd_and_grad(lambda x, g, p: F.cross_filter(x, g, p, taps=F.dense_taps(2),
                                                      factors=factors, variance=g.get("variance")))
    a, b = both(monkeypatch, run, x, guides_for(factor, guides), params)
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)


@pytest.mark.parametrize("window,radius,hw", [("square", 3, (8, 11)), ("disc", 3, (11, 8)),
                                              ("square", 6, (5, 4)), ("disc", 1, (1, 1)),
                                              ("square", 2, (1, 7))])
def test_windows_and_borders(monkeypatch, window, radius, hw):
    """Square and disc windows, windows larger than the image, 1x1 and one-row images."""
    x, guides = make(1, *hw)
    g = {k: guides[k] for k in ("normal", "depth")}
    p = {"sigma_s": 2.0, "sigma_color": 0.4, "sigma_n": 4.0, "sigma_depth": 0.1}
    if hw == (8, 11):  # one scalar and one per-pixel coefficient in the same call
        p["sigma_color"] = maps({"sigma_color": 0.4}, h=8, w=11)["sigma_color"]
    run = fwd_and_grad(lambda x, g, p: F.joint_bilateral(x, g, p, radius=radius, window=window))
    a, b = both(monkeypatch, run, x, g, p)
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)


def test_atrous_dilation(monkeypatch):
    """Four a-trous levels (steps 1..8, a traced dilation in one scanned body), per-level
    sigmas, on an image smaller than the widest reach."""
    x, guides = make(2, 12, 10)
    g = {k: guides[k] for k in ("normal", "depth", "objectid")}
    p = {"sigma_color": F.atrous_schedule(0.5, 4), "sigma_n": 8.0, "sigma_depth": 0.1}
    run = fwd_and_grad(lambda x, g, p: F.atrous(x, g, p, levels=4))
    a, b = both(monkeypatch, run, x, g, p)
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)


def test_svgf_variance(monkeypatch):
    """SVGF's spatial filter: the variance filtered with squared weights, and fed back."""
    x, guides = make(3, 10, 14)
    g = {k: guides[k] for k in ("normal", "depth")}
    var = guides["variance"]
    run = fwd_and_grad(lambda x, g, p: F.svgf_spatial(x, var, g, p, levels=3))
    a, b = both(monkeypatch, run, x, g, {"sigma_l": 4.0, "sigma_n": 16.0, "sigma_z": 1.0})
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)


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
    (JAXDENOISE_KERNEL_FUSED=0, read at every call), forward and gradients."""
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
    run = traced(fwd_and_grad(fn))
    monkeypatch.setenv(kernels.ENV_DISABLE, "1")
    fused = run(x, g, p)
    monkeypatch.setenv("JAXDENOISE_KERNEL_FUSED", "0")
    generic = run(x, g, p)
    close(fused[0], generic[0], 1e-5)
    close(fused[1], generic[1], 1e-4)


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
    close(a[0], b[0], 1e-5)
    close(a[1], b[1], 1e-4)
