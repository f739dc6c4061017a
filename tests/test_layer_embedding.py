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
    b = np.full((model.config.layers, cfg.levels, kk), -100.0, np.float32)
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


@pytest.mark.parametrize("layers", [2, 3])
def test_identity_kernels_give_the_pixel_mean(frame, layers):
    cfg = LE.layer_config(layers, E, hidden=(8,), unet=(4, 6), k=3, levels=2)
    model = _random_model(cfg=cfg)
    assert model.split["w"].shape == (2 * E, layers)
    out = RUN(_identity_kernels(model), frame)
    np.testing.assert_allclose(out, frame.color, rtol=1e-5, atol=1e-6)


def test_constant_samples_stay_constant(frame):
    s = np.array(frame.samples)
    s[..., 0:3] = np.asarray(frame.albedo)[:, :, None] * np.float32(0.7)  # light 0.7 everywhere
    out = RUN(_random_model(), frame._replace(samples=s))
    np.testing.assert_allclose(out, np.asarray(frame.albedo) * 0.7, rtol=1e-5)


def test_output_lies_within_the_sample_lights(frame):
    """The composite is a convex combination of sample lights, whatever the kernels."""
    from jaxdenoise.pipeline import demodulate, remodulate

    out = np.asarray(RUN(_random_model(seed=8), frame))
    light = np.asarray(demodulate(frame.samples[..., :3], frame.albedo[:, :, None])[0])
    lo, hi = light.min(axis=(0, 1, 2)), light.max(axis=(0, 1, 2))
    bound = lambda v: np.asarray(remodulate(np.broadcast_to(v, out.shape), frame.albedo))  # noqa: E731
    assert np.all(out <= bound(hi) * (1 + 1e-5) + 1e-7)
    assert np.all(out >= bound(lo) * (1 - 1e-5) - 1e-7)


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


@pytest.fixture(scope="module")
def small():
    """A procedural scene 40x40 at 2 spp with samples, and its 64 spp reference."""
    from tracer.procedural import random_scene

    kw = dict(width=40, height=40, quiet=True)
    sc = random_scene(2)
    noisy = frame_from_render(tracer.render(sc, spp=2, seed=1, samples=True, **kw))
    ref = frame_from_render(tracer.render(sc, spp=64, seed=9, **kw)).color
    return noisy, ref


@pytest.mark.slow  # about 10 s; tiling of every learned model is also held by test_tiles
def test_tiles_give_the_untiled_image(small):
    from jaxdenoise import tiles

    m = _random_model(seed=4)
    whole = np.asarray(RUN(m, small[0]))
    halo = m.reach
    tiled = tiles.denoise_tiled(m, small[0], tile=8, call=lambda d, f: d(f)).color
    assert tiles.layout((40, 40), 8, halo, m.align)[0].size < (40, 40)  # really tiled
    np.testing.assert_allclose(tiled, whole, rtol=1e-4, atol=1e-6)


@pytest.mark.slow  # about 6 s; training.fit_weights' resume is held by test_training
def test_resume_reaches_the_uninterrupted_weights(small, tmp_path):
    from jaxdenoise.kpcn.data import Pair
    from jaxdenoise.layer_embedding import train as T

    arr = T.prepare([Pair(small[0], small[1], 2, "proc2/2spp")])
    kw = dict(batch=2, size=12, margin=2, val_crops=2, eval_every=2, seed=3, quiet=True,
              devices=None)
    m = _random_model(seed=6)
    full, hist = T.train(m, arr, arr, steps=4, **kw)
    ck = str(tmp_path / "run.ckpt.jdn")
    T.train(m, arr, arr, steps=2, checkpoint=ck, **kw)
    resumed, hist2 = T.train(m, arr, arr, steps=4, checkpoint=ck, resume=True, **kw)
    assert hist2.val == hist.val and hist.steps == 4
    for a, b in zip(jax.tree.leaves(T.weights_of(full)), jax.tree.leaves(T.weights_of(resumed))):
        np.testing.assert_array_equal(a, b)


def _shipped():
    path = registry.shipped_path("layer_embedding")
    if not path.is_file():
        pytest.skip("no shipped layer-embedding model")
    return path


def test_shipped_model_round_trips(tmp_path):
    d, meta = registry.load_file(_shipped())
    assert isinstance(d, LE.LayerEmbedding) and registry.name_of(d) == "layer_embedding"
    assert "command" in meta and _shipped().stat().st_size < 4e6
    registry.save(tmp_path / "copy.jdn", d, meta)
    back, meta2 = registry.load_file(tmp_path / "copy.jdn")
    assert back.config == d.config and meta2 == meta
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(d)):
        np.testing.assert_array_equal(a, b)


def test_registry_offers_it_only_with_samples_and_keeps_kpcn_first(frame):
    _shipped()
    ok, other = registry.available(frame._replace(samples=None))
    assert "layer_embedding" in other
    ok, _ = registry.available(frame)
    assert "layer_embedding" in ok and registry.choose(frame)[0] == "kpcn"
    with pytest.raises(registry.MethodError, match="needs samples"):
        registry.choose(frame._replace(samples=None), "layer_embedding")


def test_cli_reads_the_sample_file_or_says_it_is_missing(tmp_path, capsys):
    from jaxdenoise.cli import main

    _shipped()
    r = tracer.render("cornell", spp=2, width=12, height=12, seed=3, samples=True)
    r.write(tmp_path / "with.exr")
    plain = tracer.render("cornell", spp=2, width=12, height=12, seed=3)
    plain.write(tmp_path / "plain.exr")
    assert main(["denoise", str(tmp_path / "plain.exr"), "-o", str(tmp_path / "o.exr"),
                 "--method", "layer_embedding"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no sample file plain.samples.exr" in err[0], err
    tiny = tmp_path / "tiny.jdn"
    registry.save(tiny, _random_model(seed=7))
    assert main(["denoise", str(tmp_path / "with.exr"), "-o", str(tmp_path / "o.exr"), "-q",
                 "--method", str(tiny)]) == 0
    assert (tmp_path / "o.exr").is_file()


@pytest.mark.slow
def test_a_megapixel_frame_denoises_in_bounded_memory(tmp_path):
    """1024 x 1024 at 4 spp (synthetic samples) through the shipped model, by tiles, in a
    fresh process whose peak resident memory is measured."""
    import subprocess
    import sys
    import textwrap

    _shipped()
    code = textwrap.dedent("""
        import resource, numpy as np
        from jaxdenoise import api, registry, tiles
        from jaxdenoise.frame import Frame
        rng = np.random.default_rng(0)
        h = w = 1024
        s = rng.random((h, w, 4, 19), dtype=np.float32)
        n = s[..., 12:15]; s[..., 12:15] = n / np.linalg.norm(n, axis=-1, keepdims=True)
        frame = Frame(color=s[..., :3].mean(2), albedo=s[..., 9:12].mean(2), samples=s)
        d = registry.load("layer_embedding")
        out = api.run(d, frame, tile=256).color
        assert out.shape == (h, w, 3) and np.isfinite(out).all()
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=1200)
    assert res.returncode == 0, res.stderr[-2000:]
    peak_gb = float(res.stdout.strip().splitlines()[-1])
    assert peak_gb < 4.0, peak_gb
