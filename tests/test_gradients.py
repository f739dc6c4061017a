"""Gradients checked against central finite differences in float64, for the parameters the
other tests only check for finiteness: the temporal filters' (SVGF's sigma_l, sigma_n, sigma_z,
alpha_moments; TAA's taa_alpha and taa_gamma, through reprojection), the a-trous filter's
per-level and per-pixel parameters, and the Gaussian's map.

Each check: d = a random direction in the parameter's own shape, g . d (reverse mode through
the filters' custom VJPs) against (L(p + e d) - L(p - e d)) / 2e. Tiny sequences and images
keep the compilations short; float64 makes 1e-6 agreement meaningful.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise.classical import ATrous, Gaussian
from jaxdenoise.frame import Frame, stack_frames
from jaxdenoise.temporal import SVGF, TAA, Chain, run_sequence
from jaxdenoise.temporal.svgf import SVGFConfig
from jaxdenoise.temporal.synthetic import layered_sequence

EPS = 1e-5


def _f64(tree):
    return jax.tree.map(lambda a: jnp.asarray(a, jnp.float64)
                        if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, tree)


def _check(loss, d0, names, seed=0):
    """For each named parameter, the directional derivative against central differences."""
    grad = jax.jit(jax.grad(loss))(d0).parameters()
    value = jax.jit(loss)
    rng = np.random.default_rng(seed)
    for name in names:
        p = d0.parameters()[name]
        d = jnp.asarray(rng.normal(size=np.shape(p)), jnp.float64) * p
        shifted = lambda s: value(d0.replace_parameters(**{name: p + s * d}))  # noqa: E731
        fd = (float(shifted(EPS)) - float(shifted(-EPS))) / (2 * EPS)
        an = float(jnp.vdot(grad[name], d))
        assert abs(fd) > 1e-9, name                       # the loss depends on it here
        assert an == pytest.approx(fd, rel=1e-4, abs=1e-10), (name, an, fd)


@pytest.fixture(scope="module")
def sequence():
    noisy, refs = layered_sequence(4, 10, 12, pan=8.0, noise=0.5, seed=4)
    frames = stack_frames(noisy)
    # the synthetic layers are flat planes facing the camera: tilt their normals and roughen
    # their depth a little, so that sigma_n and sigma_z matter
    rng = np.random.default_rng(5)
    n = np.asarray(frames.normal) + 0.3 * rng.normal(size=frames.normal.shape)
    z = np.asarray(frames.depth) * (1 + 0.02 * rng.normal(size=frames.depth.shape))
    frames = frames._replace(normal=jnp.asarray(n / np.linalg.norm(n, axis=-1, keepdims=True)),
                             depth=jnp.asarray(z))
    return frames, jnp.stack([jnp.asarray(r.color) for r in refs])


def test_temporal_parameters_through_reprojection(sequence):
    with jax.enable_x64(True):
        frames, ref = _f64(sequence)
        # alphas above 1/history, so that max(alpha, 1/h) depends on them from frame 3 on
        chain = _f64(Chain((SVGF(alpha=0.3, alpha_moments=0.35,
                                 config=SVGFConfig(levels=1, spatial_frames=2)),
                            TAA(taa_alpha=0.3, taa_gamma=0.8))))

        def loss(d):
            x = run_sequence(d, frames).color
            return jnp.mean((x - ref) ** 2 / (ref ** 2 + 0.01))

        _check(loss, chain, ("sigma_l", "sigma_n", "sigma_z", "alpha", "alpha_moments",
                             "taa_alpha", "taa_gamma"))


def _frame(h=10, w=12, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.normal(size=(h, w, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return Frame(color=rng.random((h, w, 3)) + 0.1, albedo=0.2 + 0.8 * rng.random((h, w, 3)),
                 normal=n, depth=2 + rng.random((h, w, 1)))


def test_atrous_per_level_and_per_pixel_parameters():
    with jax.enable_x64(True):
        f = _f64(_frame())
        ref = f.color * 0.9
        rng = np.random.default_rng(1)
        d0 = _f64(ATrous(levels=2, sigma_color=jnp.array([0.6, 0.3]),
                         sigma_n=jnp.asarray(8 + 8 * rng.random((10, 12))),     # per pixel
                         sigma_depth=jnp.asarray(0.05 + 0.05 * rng.random((2, 10, 12)))))

        def loss(d):
            return jnp.mean((d(f).color - ref) ** 2)

        _check(loss, d0, ("sigma_color", "sigma_n", "sigma_depth"))


def test_gaussian_scalar_and_map():
    with jax.enable_x64(True):
        f = _f64(_frame())
        ref = f.color * 0.9
        for sigma in (jnp.float64(0.8), jnp.asarray(0.5 + np.random.default_rng(2).random((10, 12)))):
            d0 = _f64(Gaussian(sigma_s=sigma, radius=2))
            _check(lambda d: jnp.mean((d(f).color - ref) ** 2), d0, ("sigma_s",))
