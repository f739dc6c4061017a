"""The recurrent denoising autoencoder (jaxdenoise.rae): gradients through the recurrence,
the recurrence's mechanics, the step interface against the batched training core, save/load,
resume, memory, and the moving procedural camera it trains on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import registry
from jaxdenoise.frame import Frame
from jaxdenoise.rae import model as M
from jaxdenoise.rae import network, train
from jaxdenoise.rae.network import RAEConfig
from jaxdenoise.temporal import filter_sequence

TINY = RAEConfig((3, 4))
_core = jax.jit(M.denoise_sequence, static_argnums=1)  # one compilation per shape
T, H, W = 3, 8, 8


def _arrays(seed=0, t=T, h=H, w=W, n=1):
    rng = np.random.default_rng(seed)
    color = rng.gamma(1.0, 0.5, (n, t, h, w, 3)).astype(np.float32)
    albedo = rng.uniform(0.2, 0.9, (n, t, h, w, 3)).astype(np.float32)
    normal = np.broadcast_to(np.float32([0, 0, 1]), (n, t, h, w, 3))
    depth = rng.uniform(1, 3, (n, t, h, w, 1)).astype(np.float32)
    rough = rng.uniform(0, 1, (n, t, h, w, 1)).astype(np.float32)
    motion = rng.uniform(-1.5, 1.5, (n, t, h, w, 2)).astype(np.float32)
    x = np.asarray(network.features(color, albedo, normal, depth, rough))
    ref = (color * 0.5 + 0.1).astype(np.float32)
    geom = np.asarray(M.geometry(depth, normal))
    return (train.Arrays(x, albedo, ref, geom, motion),
            (color, albedo, normal, depth, rough, motion))


def _frames(parts, i=0):
    color, albedo, normal, depth, rough, motion = parts
    return [Frame(color[i, t], albedo[i, t], np.ascontiguousarray(normal[i, t]), depth[i, t],
                  roughness=rough[i, t], motion=motion[i, t]) for t in range(color.shape[1])]


def _model(cfg, seed=1):
    """An RAE of ``cfg`` with He-normal weights drawn by numpy (no compilation)."""
    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(lambda k: network.init(k, cfg), jax.random.PRNGKey(0))
    weights = jax.tree.map(lambda s: jnp.asarray(rng.normal(size=s.shape) * np.sqrt(
        2.0 / (9 * s.shape[2])) if len(s.shape) == 4 else rng.normal(size=s.shape) * 0.1,
        jnp.float32), shapes)
    return M.RAE(weights, cfg)


@pytest.fixture(scope="module")
def tiny():
    return _model(TINY)


def test_gradient_through_the_recurrence_matches_finite_differences(tiny):
    """The last frame's output, differentiated through the scan, in float64: its gradient in
    the weights matches central differences, and it reaches the first frame's input (only
    through the hidden state)."""
    arr, _ = _arrays()
    with jax.enable_x64(True):
        x64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), t)  # noqa: E731
        w0, x0, albedo = x64(tiny.weights), x64(arr.x), x64(arr.albedo)

        @jax.jit
        def f(w, x):
            return jnp.mean(jnp.log1p(M.denoise_sequence(w, TINY, x, albedo)[:, -1]))

        gw, gx = jax.jit(jax.grad(f, argnums=(0, 1)))(w0, x0)
        rng = np.random.default_rng(3)
        v = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), w0)
        eps = 1e-6
        fd = (f(jax.tree.map(lambda a, d: a + eps * d, w0, v), x0)
              - f(jax.tree.map(lambda a, d: a - eps * d, w0, v), x0)) / (2 * eps)
        an = sum(jnp.vdot(a, d) for a, d in zip(jax.tree.leaves(gw), jax.tree.leaves(v)))
        assert abs(float(fd) - float(an)) <= 1e-4 * abs(float(an))
        assert float(jnp.abs(gx[:, 0]).max()) > 0


def test_without_its_state_weights_the_model_is_the_same_on_every_frame_of_a_still_sequence(tiny):
    arr, parts = _arrays()
    still = jnp.repeat(jnp.asarray(arr.x[:, :1]), T, axis=1)
    albedo = jnp.repeat(jnp.asarray(arr.albedo[:, :1]), T, axis=1)
    out = _core(tiny.weights, TINY, still, albedo)
    assert float(jnp.abs(out[:, 1] - out[:, 0]).max()) > 1e-6  # the state changes frame 1
    cut = dict(tiny.weights)
    for lev, c in enumerate(TINY.widths):  # zero the weights that read the hidden state
        w, b = cut[f"e{lev}_1"]
        cut[f"e{lev}_1"] = (w.at[:, :, c:, :].set(0.0), b)
    out = _core(cut, TINY, still, albedo)
    np.testing.assert_array_equal(np.asarray(out[:, 1:]),
                                  np.broadcast_to(np.asarray(out[:, :1]), out[:, 1:].shape))


def test_step_interface_equals_the_batched_core_and_pads_odd_sizes(tiny):
    arr, parts = _arrays(h=16, w=16)
    frames = _frames(parts)
    seq = filter_sequence(tiny, frames).color
    core = _core(tiny.weights, TINY, arr.x, arr.albedo)[0]
    np.testing.assert_allclose(seq, np.asarray(core), rtol=1e-5, atol=1e-6)
    first = tiny(frames[0]).color
    np.testing.assert_allclose(np.asarray(first), seq[0], rtol=1e-5, atol=1e-6)
    _, odd = _arrays(t=2, h=7, w=5)
    out = filter_sequence(tiny, _frames(odd)).color
    assert out.shape == (2, 7, 5, 3) and np.all(np.isfinite(out)) and np.all(out >= 0)
    assert "motion" not in tiny.needs


def test_kernel_output_keeps_constant_light_and_steps_like_the_core():
    """With predicted kernels (``RAEConfig.kernels``) the output averages the noisy
    illumination: constant light stays constant whatever the weights; the step interface
    equals the batched core; a warm start takes the weights whose shapes match."""
    cfg = RAEConfig((3, 4), kernels=2)
    model = _model(cfg, seed=2)  # random output weights too: kernels far from a box
    arr, parts = _arrays(h=8, w=8)
    const = (0.37 * parts[1]).astype(np.float32)  # illumination 0.37 under every albedo
    frames = _frames((const,) + parts[1:])
    seq = filter_sequence(model, frames).color
    np.testing.assert_allclose(seq, const[0], rtol=1e-5)
    x = np.asarray(network.features(const, *parts[1:5]))
    core = _core(model.weights, cfg, x, arr.albedo)[0]
    np.testing.assert_allclose(seq, np.asarray(core), rtol=1e-5, atol=1e-6)
    start = _model(TINY).weights
    warm = train.matching_weights(network.init(jax.random.PRNGKey(0), cfg), start)
    assert all(np.array_equal(warm[k][0], start[k][0]) for k in warm if k != "out")
    assert warm["out"][0].shape == (3, 3, 3, 50) and not np.any(warm["out"][0])
    grown = train.matching_weights(network.init(jax.random.PRNGKey(0), HISTORY), start)
    w, b = grown["e0_0"]
    assert w.shape[2] == network.N_IN + network.N_HISTORY
    np.testing.assert_array_equal(w[:, :, :network.N_IN], start["e0_0"][0])
    assert not np.any(w[:, :, network.N_IN:])


HISTORY = RAEConfig((3, 4), kernels=2, history=True)
GUIDED = RAEConfig((3, 4), kernels=2, history=True, guided=True)
CLAMPED = RAEConfig((3, 4), kernels=2, history=True, guided=True, outlier_clamp=8.0,
                    history_clamp=1, guide_floor=0.5)


@pytest.mark.parametrize("cfg", [HISTORY, GUIDED, CLAMPED], ids=["history", "guided", "clamped"])
def test_history_output_keeps_constant_light_and_steps_like_the_core(cfg):
    """With the temporal accumulation (``RAEConfig.history``), guided kernels or not, the
    output is still an average of noisy illumination: constant light stays constant through
    the warps; the step interface equals the batched core; the model needs motion vectors."""
    model = _model(cfg, seed=4)
    arr, parts = _arrays(h=8, w=8, t=4)
    const = (0.37 * parts[1]).astype(np.float32)
    seq = filter_sequence(model, _frames((const,) + parts[1:])).color
    np.testing.assert_allclose(seq, const[0], rtol=1e-5)
    seq = filter_sequence(model, _frames(parts)).color
    core = _core(model.weights, cfg, arr.x, arr.albedo, arr.geometry, arr.motion)[0]
    np.testing.assert_allclose(seq, np.asarray(core), rtol=1e-5, atol=1e-6)
    assert "motion" in model.needs
    with pytest.raises(ValueError, match="guided"):
        RAEConfig((3, 4), kernels=2, guided=True)
    with pytest.raises(ValueError, match="motion"):
        model(_frames(parts)[0]._replace(motion=None))


def test_history_clamp_bounds_by_the_same_surface_window_maximum():
    """``clamp_history`` lowers a warped value to the maximum of this frame's noisy values
    around the pixel on its own object (window of radius 1), ignores brighter pixels of other
    objects, and leaves values below the bound as they are."""
    noisy = np.full((1, 4, 5, 3), 0.2, np.float32)
    noisy[0, 1, 2] = 0.5                      # same object, inside the window of (2, 2)
    noisy[0, 2, 3] = 9.0                      # another object's light, inside the window too
    oid = np.zeros((1, 4, 5), np.float32)
    oid[0, 2, 3] = 1.0
    warped = np.full((1, 4, 5, 3), 0.1, np.float32)
    warped[0, 2, 2] = 4.0                     # a ghost: no longer in this frame's samples
    out = np.asarray(M.clamp_history(jnp.asarray(warped), jnp.asarray(noisy), jnp.asarray(oid),
                                     1))
    np.testing.assert_allclose(out[0, 2, 2], 0.5)
    keep = np.ones((4, 5), bool)
    keep[2, 2] = False
    np.testing.assert_array_equal(out[0][keep], warped[0][keep])
    with pytest.raises(ValueError, match="history_clamp"):
        RAEConfig((3, 4), kernels=2, history_clamp=1)
    with pytest.raises(ValueError, match="guide_floor"):
        RAEConfig((3, 4), kernels=2, history=True, guide_floor=1.0)


def test_history_gradient_reaches_the_first_frame_through_the_warp():
    """In float64, the last frame's output differentiated through the warped history matches
    central differences in the first frame's input; with the hidden-state weights zeroed the
    first frame is reached through the warped output alone."""
    model = _model(HISTORY, seed=5)
    cut = dict(model.weights)
    for lev, c in enumerate(HISTORY.widths):
        w, b = cut[f"e{lev}_1"]
        cut[f"e{lev}_1"] = (w.at[:, :, c:, :].set(0.0), b)
    arr, _ = _arrays(t=3, seed=6)
    with jax.enable_x64(True):
        x64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), t)  # noqa: E731
        w0, a = x64(cut), x64(arr)

        @jax.jit
        def f(x0):
            x = a.x.at[:, 0].set(x0)
            out = M.denoise_sequence(w0, HISTORY, x, a.albedo, a.geometry, a.motion)
            return jnp.mean(jnp.log1p(out[:, -1]))

        g = jax.grad(f)(a.x[:, 0])
        assert float(jnp.abs(g[..., :3]).max()) > 0
        v = jnp.asarray(np.random.default_rng(7).normal(size=g.shape))
        eps = 1e-6
        fd = (f(a.x[:, 0] + eps * v) - f(a.x[:, 0] - eps * v)) / (2 * eps)
        assert abs(float(fd) - float(jnp.vdot(g, v))) <= 1e-5 * abs(float(fd)) + 1e-12


def test_save_load_round_trip(tiny, tmp_path):
    path = registry.save(tmp_path / "rae.jdn", tiny, {"note": "tiny"})
    back, meta = registry.load_file(path)
    assert type(back) is M.RAE and back.config == TINY and meta["note"] == "tiny"
    for a, b in zip(jax.tree.leaves(tiny.weights), jax.tree.leaves(back.weights)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_shipped_model_loads_by_name_and_is_no_single_frame_method():
    assert "rae" not in registry.names()
    if not registry.shipped_path("rae").is_file():
        pytest.skip("jaxdenoise/models/rae.jdn not trained")
    assert isinstance(registry.load("rae"), M.RAE)


def test_resume_equals_an_uninterrupted_run(tiny, tmp_path):
    arr, _ = _arrays(n=2, t=4, h=8, w=8)
    kw = dict(batch=1, frames=3, size=8, margin=1, eval_every=2, quiet=True, seed=5)
    full, _ = train.train(tiny, arr, arr, steps=4, **kw)
    ck = str(tmp_path / "ck.jdn")
    train.train(tiny, arr, arr, steps=2, checkpoint=ck, **kw)
    resumed, hist = train.train(tiny, arr, arr, steps=4, checkpoint=ck, resume=True, **kw)
    assert hist.steps == 4
    for a, b in zip(jax.tree.leaves(full.weights), jax.tree.leaves(resumed.weights)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_sequence_loss_terms():
    rng = np.random.default_rng(0)
    ref = jnp.asarray(rng.uniform(0, 2, (1, 4, 12, 12, 3)), jnp.float32)
    loss = jax.jit(train.sequence_loss)
    total, (ls, lg, lt, lr) = loss(ref, ref)
    assert float(total) == 0.0
    shifted = ref * 2.0  # the same everywhere: no temporal error beyond the spatial one
    total, (ls, lg, lt, lr) = loss(shifted, ref)
    assert float(ls) > 0 and float(lg) > 0 and float(lt) > 0
    np.testing.assert_allclose(float(total), 0.8 * ls + 0.1 * lg + 0.1 * lt, rtol=1e-6)
    # L_r: each frame's relMSE (here the error is the reference itself), by the frames' weights
    r2 = np.asarray(ref) ** 2
    per_frame = (r2 / (r2 + 0.01)).mean(axis=(0, 2, 3, 4))
    np.testing.assert_allclose(float(lr), float(np.sum(train.frame_weights(4) * per_frame)),
                               rtol=1e-5)
    flick = ref.at[:, 1::2].multiply(1.5)  # alternate frames brighter: temporal error
    _, (_, _, lt_f, _) = loss(flick, ref)
    steady = ref * 1.5 ** 0.5
    _, (_, _, lt_s, _) = loss(steady, ref)
    assert float(lt_f) > float(lt_s)
    w = train.frame_weights(8)
    assert np.isclose(float(w.sum()), 1.0) and np.all(np.diff(np.asarray(w)) > 0)


def test_moving_procedural_camera():
    from tracer.procedural import random_scene

    still, moving = random_scene(3), random_scene(3, moving=True)
    assert np.array_equal(still.tris, moving.tris)
    assert still.camera(0) == still.camera(5)
    np.testing.assert_allclose(moving.camera(0).origin, still.camera(0).origin, rtol=1e-12)
    assert moving.camera(5).origin != still.camera(5).origin
    assert random_scene(3, moving=True).camera(7) == moving.camera(7)


@pytest.mark.slow
def test_overfitting_one_short_sequence_lowers_the_loss_tenfold(tiny):
    arr, _ = _arrays(t=3, h=16, w=16)
    _, hist = train.train(_model(RAEConfig((8, 8)), 0), arr, arr,
                          steps=2000, batch=1, frames=3, size=16, margin=0, lr=3e-3,
                          eval_every=250, patience=100, quiet=True)
    assert min(hist.val) < hist.val[0] / 10


def _temp_bytes(fn, *args) -> int:
    stats = jax.jit(fn).lower(*args).compile().memory_analysis()
    return stats.temp_size_in_bytes + stats.output_size_in_bytes


@pytest.mark.slow
def test_memory_of_a_1024_frame_and_of_a_16_frame_training_step():
    model = _model(RAEConfig())
    f = jax.ShapeDtypeStruct((1024, 1024, 3), jnp.float32)
    one = jax.ShapeDtypeStruct((1024, 1024, 1), jnp.float32)
    frame = Frame(f, f, f, one, roughness=one)
    step = lambda m, fr: m.step(m.init(fr), fr)[1].color  # noqa: E731
    assert _temp_bytes(step, model, frame) < 2 * 2 ** 30
    x = jax.ShapeDtypeStruct((1, 16, 128, 128, network.N_IN), jnp.float32)
    c = jax.ShapeDtypeStruct((1, 16, 128, 128, 3), jnp.float32)
    grad = jax.grad(lambda w, b: train.loss(w, model, b, 4))
    assert _temp_bytes(grad, model.weights, train.Arrays(x, c, c)) < 2 * 2 ** 30


def test_light_scaling_of_crops_scales_the_illumination_and_the_reference():
    arr, parts = _arrays(n=2, t=4)
    k = np.float32([[1.0, 1.0, 1.0], [2.0, 0.5, 1.5]])
    out = train.light_scale(arr, k)
    np.testing.assert_allclose(out.x[0], arr.x[0], atol=1e-6)
    illum = np.expm1(out.x[1, ..., :3])
    np.testing.assert_allclose(illum, np.expm1(arr.x[1, ..., :3]) * k[1], rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(out.x[..., 3:], arr.x[..., 3:])
    np.testing.assert_allclose(out.reference[1], arr.reference[1] * k[1], rtol=1e-6)
    rng = np.random.default_rng(0)
    a = train.crops(arr, rng, 3, 2, 8, tint=0.6, exposure=1.0)
    assert a.x.shape == (3, 2, 8, 8, network.N_IN) and np.all(np.isfinite(a.x))
