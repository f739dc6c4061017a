"""At the extremes (sigmas 1e-6 and 1e6, radiance 1e6, float16 input), the float32 values and
gradients of the filters against the same filter run in float64 (``jax.enable_x64``, inputs
cast up), not only checked to be finite.

Gradients are compared as sensitivities, a * dL/da (the change of L per relative change of a
leaf a: a parameter, the colour, a guide), so that parameters, colours and guides of any unit
are held to one scale: S = sum |terms of L|, the size of the loss that float32 rounds. The
bound on each leaf is max |a (g - g64)| <= eps(g) * max |a g64| + 1e-6 S (eps: the leaf's
gradient dtype, 1.2e-7 for float32, 9.8e-4 for a float16 input's colour gradient). Measured
on these cases the float32 errors are at most 3e-8 S (values: 2e-7 relative; float16 input
after its promotion: 4e-7), so the bound leaves 30x of room; a gradient wrong by 1e-4 of a
leaf's largest sensitivity fails it (checked below). A sensitivity below 1e-6 S (sigma_s at
1e6: 2e-16 S) is not resolvable in float32 and the bound only asks that it stay as small.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from filters_data import SCALAR_PARAMS, make
from jaxdenoise import filters as F
from jaxdenoise.classical import NAMED
from jaxdenoise.xla import jit
from studies import extremes

FLOOR = 1e-6
ALL = ("spatial", "color_var", "luminance_svgf", "normal", "depth", "depth_svgf", "albedo",
       "roughness", "objectid")
ALL_PARAMS = ("sigma_s", "color_k", "sigma_l", "sigma_n", "sigma_depth", "sigma_z",
              "sigma_albedo", "sigma_roughness")


def _up(tree):
    """Every floating leaf as a float64 array (call under jax.enable_x64)."""
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64)
                        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def _excess(values, g, g64, scale):
    """How far the sensitivity error of one leaf is over its bound (<= 0: within)."""
    a = np.asarray(values, np.float64)
    err = np.max(np.abs(a * (np.asarray(g, np.float64) - np.asarray(g64))), initial=0.0)
    bound = (np.finfo(np.asarray(g).dtype).eps * np.max(np.abs(a * np.asarray(g64)), initial=0.0)
             + FLOOR * scale)
    return err - bound


def _assert_matches_float64(out, out64, leaves, scale, what):
    """out vs out64 within 2e-6 of max |out64|; leaves: name -> (values, grad, grad64)."""
    out, out64 = np.asarray(out, np.float64), np.asarray(out64)
    np.testing.assert_allclose(out, out64, rtol=0, atol=2e-6 * np.abs(out64).max(), err_msg=what)
    for name, (a, g, g64) in leaves.items():
        assert _excess(a, g, g64, scale) <= 0, (what, name, _excess(a, g, g64, scale))


# -- the cross filter, every factor, one parameter at an extreme --------------------------------

def _jbf_loss(x, gf, ids, p):
    out = F.joint_bilateral(x, dict(gf, objectid=ids), p, radius=1, factors=ALL)
    terms = out ** 2 * jnp.arange(3.0)
    return jnp.sum(terms), (out, jnp.sum(jnp.abs(terms)))


_jbf = jax.jit(jax.value_and_grad(_jbf_loss, argnums=(0, 1, 3), has_aux=True))


def _jbf_run(x, g, p):
    gf = {k: v for k, v in g.items() if k != "objectid"}
    (_, (out, scale)), (gx, gg, gp) = _jbf(x, gf, g["objectid"], p)
    leaves = {"colour": (x, gx), **{k: (gf[k], gg[k]) for k in gg}, **{k: (p[k], gp[k]) for k in p}}
    return out, float(scale), leaves


CROSS_CASES = [(k, s) for k in ALL_PARAMS for s in (1e-6, 1e6)]


@pytest.mark.parametrize("radiance", [1.0, 1e6])
def test_cross_filter_at_extreme_parameters_matches_float64(radiance):
    x, g = make(0)
    x, g = x * np.float32(radiance), dict(g, variance=g["variance"] * np.float32(radiance ** 2))
    for name, sigma in [(None, None)] + CROSS_CASES:
        p = {k: jnp.float32(SCALAR_PARAMS[k]) for k in ALL_PARAMS}
        if name:
            p[name] = jnp.float32(sigma)
        out, _, leaves = _jbf_run(x, g, p)
        with jax.enable_x64(True):
            out64, scale, leaves64 = _jbf_run(_up(x), _up(g), _up(p))
        what = f"radiance {radiance:g}, {name} = {sigma}"
        _assert_matches_float64(out, out64, {k: (a, gr, leaves64[k][1])
                                             for k, (a, gr) in leaves.items()}, scale, what)
        if name is None:  # the comparison can tell a wrong gradient at this scale
            a, gr = leaves["colour"]
            wrong = np.array(gr)
            i = np.unravel_index(np.argmax(np.abs(a * leaves64["colour"][1])), wrong.shape)
            wrong[i] += 1e-4 * np.max(np.abs(a * leaves64["colour"][1])) / a[i]
            assert _excess(a, wrong, leaves64["colour"][1], scale) > 0
            assert _excess(a, gr, leaves64["colour"][1], scale) <= 0


def _denoiser_loss(d, color, frame, ct):
    out = d(frame._replace(color=color)).color
    terms = out * ct
    return jnp.sum(terms), (out, jnp.sum(jnp.abs(terms)))


_denoiser = jit(jax.value_and_grad(_denoiser_loss, argnums=(0, 1), has_aux=True))


def _denoiser_run(d, frame, ct):
    (_, (out, scale)), (gd, gc) = _denoiser(d, jnp.asarray(frame.color), frame, ct)
    grads = gd.parameters()
    leaves = {"colour": (frame.color, gc), **{k: (v, grads[k]) for k, v in d.parameters().items()}}
    return out, float(scale), leaves


@pytest.mark.parametrize("sigma", [1e-6, 1.0, 1e6])
def test_cross_filter_with_zero_albedo_and_variance_matches_float64(sigma):
    """Every parameter at one value, a pixel at 1e6 and one at 0, albedo and variance 0."""
    x, g = make(0)
    x[2, 3], x[4, 4] = 1e6, 0.0
    g = dict(g, albedo=np.zeros_like(g["albedo"]), variance=np.zeros_like(g["variance"]))
    p = {k: jnp.float32(sigma) for k in ALL_PARAMS}
    out, _, leaves = _jbf_run(x, g, p)
    with jax.enable_x64(True):
        out64, scale, leaves64 = _jbf_run(_up(x), _up(g), _up(p))
    _assert_matches_float64(out, out64, {k: (a, gr, leaves64[k][1])
                                         for k, (a, gr) in leaves.items()}, scale, f"{sigma}")


# -- the classical denoisers on the extreme frames of studies.extremes ---------------------------
# (the a-trous ones with 2 levels instead of 5: the same arithmetic, a third of the compile time)

LEVELS = {"atrous": 2, "svgf_spatial": 2}


# HDR and float16 run by default; the sigma extremes of every factor are in the joint
# bilateral tests above, so the sigma cases of every denoiser run with the slow tests
@pytest.mark.parametrize("case", [pytest.param("sigma_1e-6", marks=pytest.mark.slow),
                                  pytest.param("sigma_1e6", marks=pytest.mark.slow), "hdr_1e6",
                                  "float16"])
def test_classical_denoisers_at_the_extremes_match_float64(case):
    _, make_frame, make_params = extremes.cases(8)[case]
    frame = make_frame()
    ct = np.random.default_rng(3).standard_normal(frame.color.shape).astype(np.float32)
    for name in extremes.METHODS:
        d = NAMED[name](**({"levels": LEVELS[name]} if name in LEVELS else {}))
        params = make_params(d.parameters(), frame.color.shape[:2])
        d = d.replace_parameters(**{k: jnp.asarray(v, jnp.float32) for k, v in params.items()})
        out, _, leaves = _denoiser_run(d, frame, ct)
        assert np.asarray(out).dtype == np.float32
        with jax.enable_x64(True):
            f64 = _up(jax.tree.map(lambda a: np.asarray(a, np.float64), frame))
            out64, scale, leaves64 = _denoiser_run(_up(d), f64, _up(ct))
        _assert_matches_float64(out, out64, {k: (a, gr, leaves64[k][1])
                                             for k, (a, gr) in leaves.items()}, scale,
                                f"{case}, {name}")
