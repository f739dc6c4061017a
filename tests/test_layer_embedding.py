"""The layer-embedding denoiser (``jaxdenoise.layer_embedding``) on tiny configurations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tracer
from jaxdenoise import layer_embedding as LE
from jaxdenoise import registry
from jaxdenoise.frame import FrameError, frame_from_render
from jaxdenoise.kpcn.network import KPCNConfig
from jaxdenoise.xla import jit

E = 4
TINY = LE.LayerConfig(hidden=(8,), embedding=E,
                      kernels=KPCNConfig(E + LE.LAYERS, unet=(4, 6), k=3, levels=2))
ONE_LEVEL = dataclasses.replace(TINY, kernels=dataclasses.replace(TINY.kernels, levels=1))
RUN = jit(lambda d, f: d(f).color)  # one compilation per model structure


@pytest.fixture(scope="module")
def frame():
    """cornell 8x6 at 4 spp, with samples."""
    return frame_from_render(tracer.render("cornell", spp=4, width=8, height=6, seed=2,
                                           samples=True))


def _random_model(seed=0, cfg=TINY):
    """A tiny model whose kernel output layer is not small (kernels far from box)."""
    m = LE.new_model(seed, cfg)
    n = len(m.kernels) // 2 - 1
    k = dict(m.kernels)
    k[f"w{n}"] = jnp.asarray(np.random.default_rng(seed).normal(size=k[f"w{n}"].shape),
                             jnp.float32)
    return dataclasses.replace(m, kernels=k)


def _identity_kernels(model):
    """``model`` with kernels that keep every pixel (centre logit high, the rest low)."""
    n = len(model.kernels) // 2 - 1
    cfg = model.config.kernels
    kk = cfg.k * cfg.k
    b = np.full((LE.LAYERS, cfg.levels, kk), -100.0, np.float32)
    b[..., kk // 2] = 100.0
    k = dict(model.kernels, **{f"w{n}": jnp.zeros_like(model.kernels[f"w{n}"]),
                               f"b{n}": jnp.asarray(b.reshape(-1))})
    return dataclasses.replace(model, kernels=k)


def test_layer_weights_of_every_sample_sum_to_one(frame):
    m = _random_model()
    features = jit(LE.sample_features)(frame.samples, frame.albedo)
    emb = jit(LE.embed)(m.mlp, features)
    w = jit(LE.partition)(m.split, emb)
    assert emb.shape == (6, 8, 4, E) and w.shape == (6, 8, 4, LE.LAYERS)
    np.testing.assert_allclose(np.sum(w, axis=-1), 1.0, atol=1e-6)
    assert np.ptp(np.asarray(w)) > 0.1  # the splat is not uniform


def test_identity_kernels_give_the_pixel_mean(frame):
    out = RUN(_identity_kernels(_random_model()), frame)
    np.testing.assert_allclose(out, frame.color, rtol=1e-5, atol=1e-6)


def test_constant_samples_stay_constant(frame):
    s = np.array(frame.samples)
    s[..., 0:3] = np.asarray(frame.albedo)[:, :, None] * np.float32(0.7)  # light 0.7 everywhere
    out = RUN(_random_model(), frame._replace(samples=s))
    np.testing.assert_allclose(out, np.asarray(frame.albedo) * 0.7, rtol=1e-5)


def test_gradient_matches_finite_differences(frame):
    with jax.enable_x64(True):
        f64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), t)
        m = f64(_random_model(seed=3, cfg=ONE_LEVEL))  # one level: less to compile
        fr = f64(frame._replace(objectid=None))
        target = jnp.asarray(np.random.default_rng(0).random(fr.color.shape))

        def loss(mlp, split, kernels, samples):
            out = dataclasses.replace(m, mlp=mlp, split=split, kernels=kernels)(
                fr._replace(samples=samples))
            return jnp.mean((out.color - target) ** 2)

        args = (m.mlp, m.split, m.kernels, fr.samples)
        grads = jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(*args)
        rng = np.random.default_rng(1)
        dirs = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)) * 0.1, args)
        lossj = jit(loss)
        step = lambda s: lossj(*jax.tree.map(lambda a, d: a + s * d, args, dirs))
        eps = 1e-6
        fd = (step(eps) - step(-eps)) / (2 * eps)
        an = sum(jnp.vdot(g, d) for g, d in zip(jax.tree.leaves(grads), jax.tree.leaves(dirs)))
        assert abs(float(fd)) > 1e-6
        assert float(an) == pytest.approx(float(fd), rel=1e-5)


def test_needs_samples_and_round_trips(frame, tmp_path):
    m = _random_model(seed=5)
    with pytest.raises(FrameError, match="samples"):
        m(frame._replace(samples=None))
    registry.save(tmp_path / "le.jdn", m, {"note": "tiny"})
    back, meta = registry.load_file(tmp_path / "le.jdn")
    assert meta == {"note": "tiny"} and back.config == m.config
    assert np.array_equal(RUN(back, frame), RUN(m, frame))
    with pytest.raises(ValueError, match="reads embedding"):
        LE.new_model(0, dataclasses.replace(TINY, embedding=5))
