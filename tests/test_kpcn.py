"""KPCN: procedural scenes, kernel application, network gradient, training, model file,
inference sizes. Tiny nets and images; one shared configuration to limit compilations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import registry
from jaxdenoise.frame import Frame, frame_from_render
from jaxdenoise.kpcn import apply as A
from jaxdenoise.kpcn import data as D
from jaxdenoise.kpcn import inputs as I
from jaxdenoise.kpcn import model as M
from jaxdenoise.kpcn import train as T
from jaxdenoise.kpcn.network import KPCNConfig
from jaxdenoise.metrics import relmse
from jaxdenoise.store import StoreError

TINY = KPCNConfig(I.N_FEATURES, width=6, dilations=(1, 2), k=3, levels=2)
TINY_GUIDED = dataclasses.replace(TINY, guided=True)
TINY_UNET = dataclasses.replace(TINY_GUIDED, unet=(4, 6, 8))
TINY_BLEND = dataclasses.replace(TINY_UNET, blend=True)
TINY_CLAMPED = dataclasses.replace(TINY_BLEND, outlier_clamp=16.0)


def _jitted_color(model, frame):
    """The model's colour on the frame in one compilation (called eagerly, every operation
    of the network compiles on its own)."""
    return jax.jit(lambda m, f: m(f).color)(model, frame)


def _random_model(seed=0, scale=1.0, cfg=TINY):
    """A tiny model whose last layer is not small, so kernels are far from uniform."""
    m = M.new_model(jax.random.PRNGKey(seed), cfg)
    n = len(m.weights) // 2 - 1  # the output layer
    w = dict(m.weights)
    w[f"w{n}"] = scale * jax.random.normal(jax.random.PRNGKey(seed + 1), w[f"w{n}"].shape)
    return m.replace(weights=w)


def _synthetic(h=16, w=16, seed=0):
    """(noisy Frame, reference) of a two-level image with an edge that the normals mark."""
    rng = np.random.default_rng(seed)
    left = (np.arange(w) < w // 2)[None, :, None]
    ref_illum = np.where(left, 1.0, 0.05) * np.ones((h, w, 3))
    albedo = np.full((h, w, 3), 0.5)
    normal = np.where(left, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]) * np.ones((h, w, 3))
    noise = rng.gamma(2.0, 0.5, (h, w, 3))
    direct = ref_illum * albedo * noise
    f32 = lambda a: np.asarray(a, np.float32)
    var = f32(np.full((h, w, 1), 0.1))
    frame = Frame(color=f32(direct), albedo=f32(albedo), normal=f32(normal),
                  depth=f32(np.full((h, w, 1), 2.0)), variance=var, direct=f32(direct),
                  indirect=f32(np.zeros((h, w, 3))), direct_variance=var,
                  indirect_variance=f32(np.zeros((h, w, 1))))
    return frame, f32(ref_illum * albedo)


# -- procedural scenes and data -----------------------------------------------------------------

def test_procedural_scenes_are_seeded_and_render():
    import tracer
    from tracer.procedural import random_scene
    a, b, c = random_scene(3), random_scene(3), random_scene(4)
    assert np.array_equal(a.tris, b.tris) and np.array_equal(a.albedo, b.albedo)
    assert a.camera() == b.camera()
    assert a.tris.shape != c.tris.shape or not np.array_equal(a.tris, c.tris)
    kinds = {random_scene(s).description.split()[1] for s in range(8)}
    assert kinds == {"room", "open"}
    assert any(random_scene(s).has_glossy for s in range(8))
    assert any(random_scene(s).has_texture for s in range(8))
    r = tracer.render(a, spp=1, width=8, height=6)
    assert r.buffers["color"].shape == (6, 8, 3) and np.all(np.isfinite(r.buffers["color"]))


def test_colored_rooms_are_a_separate_seeded_family():
    import tracer
    from tracer.procedural import COLORED_ROOMS, random_scene
    a, b = random_scene(COLORED_ROOMS + 3), random_scene(COLORED_ROOMS + 3)
    assert np.array_equal(a.tris, b.tris) and "coloured room" in a.description
    assert "coloured" not in random_scene(COLORED_ROOMS - 1).description
    assert np.max(a.albedo.max(1) / (a.albedo.min(1) + 1e-6)) > 3  # saturated walls
    r = tracer.render(a, spp=2, width=12, height=10)
    c = np.asarray(r.buffers["color"])
    assert np.all(np.isfinite(c)) and c.max() > 1.0  # the light is seen directly


def test_data_pairs_are_cached_and_read_back(tmp_path):
    pairs = D.load_pairs([1], size=8, ref_spp=4, spps=(1, 2), cache_dir=str(tmp_path),
                         quiet=True)
    assert [p.spp for p in pairs] == [1, 2] and len(list(tmp_path.iterdir())) == 3
    again = D.load_pairs([1], size=8, ref_spp=4, spps=(1, 2), cache_dir=str(tmp_path),
                         render=False, quiet=True)
    for p, q in zip(pairs, again):
        assert np.array_equal(p.frame.color, q.frame.color)
        assert np.array_equal(p.reference, q.reference)
    assert D.load_pairs([2], size=8, ref_spp=4, spps=(1,), cache_dir=str(tmp_path),
                        render=False, quiet=True) == []



def test_other_renderers_folders_are_split_by_held_out_scene(tmp_path):
    """Files named as ``studies.cross_renderer --render`` names them pair with their references;
    scenes proc<N> with N held out go to the held-out list, each pair once."""
    import shutil
    from pathlib import Path
    fix = Path(__file__).parent / "fixtures"
    folder = tmp_path / "mitsuba"
    folder.mkdir()
    for scene in ("proc1", "proc7"):
        shutil.copy(fix / "mitsuba_room_32px_4spp.exr", folder / f"{scene}_32px_4spp.exr")
        shutil.copy(fix / "mitsuba_room_32px_ref8192spp.exr",
                    folder / f"{scene}_32px_ref8192spp_s0.exr")
    train, held = D.held_out_split([folder], [0, 1, 2], quiet=True)
    assert [p.name for p in train] == ["mitsuba/proc7/4spp"]
    assert [p.name for p in held] == ["mitsuba/proc1/4spp"]
    assert held[0].spp == 4 and held[0].reference.shape == (32, 32, 3)


def test_killed_data_generation_resumes_to_the_uninterrupted_files(tmp_path):
    """SIGKILL `python -m jaxdenoise.kpcn.data` once it has written a file, run it again: the
    cache then holds the files of an uninterrupted run (every channel bit for bit, the header
    but its render time; each render is written atomically and a rerun renders only what is
    missing), and no partial file under a cache name."""
    import os
    import signal
    import subprocess
    import sys
    import time

    args = ["--scenes", "1-2", "--size", "8", "--ref-spp", "16"]
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    proc = subprocess.Popen([sys.executable, "-m", "jaxdenoise.kpcn.data", *args, "--cache",
                             str(killed)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < deadline and not (
            killed.is_dir() and any(killed.glob("*.exr"))):
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_killed = len(list(killed.glob("*.exr")))
    assert D.main([*args, "--cache", str(killed)]) == 0
    assert D.main([*args, "--cache", str(whole)]) == 0
    names = sorted(p.name for p in whole.iterdir())
    assert len(names) == 2 * (len(D.SPPS) + 1) > n_killed > 0
    # no partial file under a cache name (a kill mid-write leaves at most a hidden
    # ".NAME.*" temporary, which no reader opens)
    assert sorted(p.name for p in killed.iterdir() if not p.name.startswith(".")) == names
    from tracer.exr import read_exr
    for n in names:
        (a, ha), (b, hb) = read_exr(killed / n), read_exr(whole / n)
        assert sorted(a) == sorted(b) and all(np.array_equal(a[c], b[c]) for c in a), n
        ha.pop("render_seconds"), hb.pop("render_seconds")
        assert {k: str(v) for k, v in ha.items()} == {k: str(v) for k, v in hb.items()}, n

# -- kernel application ----------------------------------------------------------------------

def test_kernel_matches_explicit_softmax_sum():
    rng = np.random.default_rng(0)
    h, w, k = 5, 6, 3
    x = rng.normal(size=(h, w, 2)).astype(np.float32)
    z = (3 * rng.normal(size=(1, k * k, h, w))).astype(np.float32)
    out = np.asarray(A.apply_kernels(jnp.asarray(x), jnp.asarray(z), k))
    ref = np.zeros_like(x)
    for y in range(h):
        for c in range(w):
            taps = [((dy + 1) * k + dx + 1, y + dy, c + dx) for dy in (-1, 0, 1)
                    for dx in (-1, 0, 1) if 0 <= y + dy < h and 0 <= c + dx < w]
            wt = np.array([np.exp(z[0, i, y, c]) for i, _, _ in taps])
            ref[y, c] = sum(wi * x[q, r] for wi, (_, q, r) in zip(wt / wt.sum(), taps))
    np.testing.assert_allclose(out, ref, atol=1e-5)


def _guides(h, w, seed=0):
    """Random guides and extreme bandwidths (1e-6..1e6) for guided kernels."""
    ks = jax.random.split(jax.random.PRNGKey(seed), 3)
    g = {"normal": jax.random.normal(ks[0], (h, w, 3)), "depth": jax.random.uniform(ks[1], (h, w, 1))}
    return g, 10.0 ** jax.random.uniform(ks[2], (2, len(A.GUIDES), h, w), minval=-6, maxval=6)


@pytest.mark.parametrize("guided", [False, True])
def test_whole_multilevel_kernel_is_non_negative_and_sums_to_one(guided):
    """The filter is linear in the image (guided: for fixed bandwidths and guides, the log
    luminance guide of a one-hot image aside): its matrix, from one-hot images, has rows
    that are non-negative and sum to one (at borders too), for extreme logits as well."""
    h, w, k, levels = 6, 7, 3, 2
    z = 30 * jax.random.normal(jax.random.PRNGKey(0), (levels, k * k, h, w))
    z = A.bound_logits(z)
    g, bw = _guides(h, w) if guided else (None, None)
    basis = jnp.eye(h * w).reshape(h * w, h, w, 1)
    if guided:  # a 3-channel image so the luminance guide is defined; rows still sum to 1
        basis = jnp.repeat(basis, 3, axis=-1)
    out = jax.vmap(lambda e: A.apply_kernels(e, z, k, bandwidths=bw, guides=g))(basis)
    mat = np.asarray(out[..., 0]).reshape(h * w, h * w).T
    assert np.all(mat >= 0) and np.all(np.isfinite(mat))
    if not guided:
        np.testing.assert_allclose(mat.sum(axis=1), 1.0, atol=1e-5)
    # a constant image stays constant: the weights of every pixel sum to one
    ones = A.apply_kernels(jnp.full((h, w, 3), 2.5), z, k, bandwidths=bw, guides=g)
    np.testing.assert_allclose(np.asarray(ones), 2.5, rtol=1e-5)


# the U-Net with guided kernels covers the shipped model's kind; the others run with the slow tests
_PLAIN_SLOW = pytest.param(TINY, id="plain", marks=pytest.mark.slow)
_GUIDED_SLOW = pytest.param(TINY_GUIDED, id="guided", marks=pytest.mark.slow)


@pytest.mark.parametrize("cfg", [_PLAIN_SLOW, pytest.param(TINY_GUIDED, id="guided"),
                                 pytest.param(TINY_BLEND, id="unet-blend",
                                              marks=pytest.mark.slow)])
def test_constant_image_stays_constant(cfg):
    frame, _ = _synthetic()
    c = np.full_like(frame.direct, 0.37)
    frame = frame._replace(color=c, direct=c, albedo=np.full_like(c, 0.5))
    out = np.asarray(_jitted_color(_random_model(scale=3.0, cfg=cfg), frame))
    np.testing.assert_allclose(out, 0.37, rtol=1e-5)


def test_kernel_size_checks():
    with pytest.raises(ValueError, match="odd"):
        A.kernel_plan(4)
    with pytest.raises(ValueError, match="logits must be"):
        A.apply_kernels(jnp.zeros((4, 4, 3)), jnp.zeros((1, 9, 4, 5)), 3)


# -- gradient and training -----------------------------------------------------------------------

@pytest.mark.parametrize("cfg", [_PLAIN_SLOW, _GUIDED_SLOW,
                                 pytest.param(TINY_BLEND, id="unet-blend")])
def test_gradient_through_net_and_kernels_matches_finite_differences(cfg):
    frame, ref = _synthetic(h=8, w=8)
    with jax.enable_x64(True):
        f64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), t)
        model = f64(_random_model(scale=0.5, cfg=cfg))
        fr, rf = f64(frame), jnp.asarray(ref, jnp.float64)

        def loss(w, direct):
            out = model.replace(weights=w)(fr._replace(direct=direct, color=direct)).color
            return relmse(out, rf)

        gw, gd = jax.jit(jax.grad(loss, argnums=(0, 1)))(model.weights, fr.direct)
        rng = np.random.default_rng(0)
        dw = jax.tree.map(lambda a: jnp.asarray(rng.normal(size=a.shape)), model.weights)
        dd = jnp.asarray(rng.normal(size=fr.direct.shape)) * fr.direct
        eps, lossj = 1e-6, jax.jit(loss)
        step = lambda s: lossj(jax.tree.map(lambda a, d: a + s * d, model.weights, dw),
                               fr.direct + s * dd)
        fd = (step(eps) - step(-eps)) / (2 * eps)
        an = sum(jnp.vdot(gw[k], dw[k]) for k in gw) + jnp.vdot(gd, dd)
        assert abs(float(fd)) > 1e-6
        assert float(an) == pytest.approx(float(fd), rel=1e-5)


def _arrays(frames_refs):
    pairs = [D.Pair(f, r, 1, "synthetic") for f, r in frames_refs]
    return T.prepare(pairs, buffers="rendered")


def test_training_sees_every_buffer_set_and_every_source_equally():
    frame, ref = _synthetic()
    plain = frame._replace(direct=None, indirect=None, direct_variance=None,
                           indirect_variance=None)
    sets = T.buffer_sets(frame)
    assert [f.direct is not None for f in sets] == [True, False, False]
    assert np.array_equal(sets[1].variance, frame.variance)
    assert not np.array_equal(sets[2].variance, frame.variance)  # estimated from the image
    assert len(T.buffer_sets(plain)) == 2
    (only,) = T.buffer_sets(plain._replace(variance=None))
    assert only.variance is not None and np.all(np.isfinite(only.variance))
    pairs = [D.Pair(frame, ref, 1, "proc0/1spp")] * 3 + [D.Pair(plain, ref, 1, "cycles/a/1spp")]
    arr = T.prepare(pairs)
    assert len(arr.weight) == 3 * 3 + 2
    np.testing.assert_allclose([arr.weight[:9].sum(), arr.weight[9:].sum()], [0.5, 0.5])
    only_plain = T.prepare(pairs[2:], buffers="plain")  # one frame each: no split, estimated
    assert len(only_plain.weight) == 2
    np.testing.assert_array_equal(only_plain.feats, arr.feats[[8, 10]])
    with pytest.raises(ValueError, match="buffers must be one of"):
        T.prepare(pairs, buffers="some")


def test_overfitting_one_crop_lowers_the_loss_tenfold():
    arr = _arrays([_synthetic(seed=1)])
    model = M.new_model(jax.random.PRNGKey(0), TINY, *T.norm_stats(arr))
    trained, hist = T.train(model, arr, arr, steps=300, batch=1, size=16, margin=0, lr=1e-2,
                            val_crops=1, eval_every=50, patience=100, quiet=True)
    assert hist.val[0] / min(hist.val) > 10, hist.val
    assert T.loss(trained.weights, trained, arr, 0) == pytest.approx(min(hist.val), rel=1e-4)


def test_training_is_deterministic_for_a_seed():
    arr = _arrays([_synthetic(seed=2), _synthetic(seed=3)])
    model = M.new_model(jax.random.PRNGKey(0), TINY, *T.norm_stats(arr))
    run = lambda: T.train(model, arr, arr, steps=4, batch=1, size=16, margin=0, lr=1e-2,
                          val_crops=1, eval_every=2, quiet=True, seed=5)[1].val
    assert run() == run()


# -- model file and inference ---------------------------------------------------------------------

def test_save_load_round_trip(tmp_path):
    frame, _ = _synthetic()
    model = _random_model(seed=3, cfg=TINY_GUIDED)
    model = model.replace(norm_mean=jnp.arange(I.N_FEATURES, dtype=jnp.float32))
    path = tmp_path / "k.jdn"
    registry.save(path, model, {"note": "x"})
    back, meta = registry.load_file(path)
    assert meta == {"note": "x"} and back.config == model.config
    for k in model.weights:
        assert np.array_equal(back.weights[k], model.weights[k])
    assert np.array_equal(back(frame).color, model(frame).color)
    (tmp_path / "bad.jdn").write_bytes(b"not a model")
    with pytest.raises(StoreError):
        registry.load_file(tmp_path / "bad.jdn")


def _scene_like(h=12, w=20, seed=3):
    """A frame with varied normals, depths and a few misses (depth 0, normal 0)."""
    rng = np.random.default_rng(seed)
    f32 = lambda a: np.asarray(a, np.float32)
    n = rng.normal(size=(h, w, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    depth = rng.uniform(1, 5, (h, w, 1))
    hole = rng.random((h, w, 1)) < 0.1
    frame = Frame(color=f32(rng.gamma(1.0, 1.0, (h, w, 3))),
                  albedo=f32(rng.uniform(0, 1, (h, w, 3))),
                  normal=f32(np.where(hole, 0, n)), depth=f32(np.where(hole, 0, depth)),
                  variance=f32(rng.uniform(0, 0.1, (h, w, 1))))
    return frame


def test_inputs_do_not_depend_on_normal_space_or_depth_unit():
    """Cycles writes camera-space normals, Mitsuba world-space; depth comes in any unit."""
    frame = _scene_like()
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))
    other = frame._replace(normal=np.asarray(frame.normal @ q.T, np.float32),
                           depth=np.asarray(frame.depth * 1000.0, np.float32))
    a, b = np.asarray(I.features(frame)), np.asarray(I.features(other))
    np.testing.assert_allclose(a, b, atol=2e-5)
    # the depth guide is log depth: the same up to a constant on the hits
    hit = ~np.asarray(I.miss(frame))[..., 0]
    ga, gb = (np.asarray(I.guides(f))[..., 3][hit] for f in (frame, other))
    np.testing.assert_allclose(ga - ga[0], gb - gb[0], atol=1e-4)
    # a changed depth *does* change the inputs (so the comparison above can fail)
    warped = frame._replace(depth=np.asarray(frame.depth ** 2, np.float32))
    assert np.abs(np.asarray(I.features(warped)) - a).max() > 0.1


def test_inputs_are_local():
    """A crop's inputs equal the whole frame's there (last row and column aside): tiles of a
    frame see what the whole frame would give them."""
    frame = _scene_like()
    whole = np.asarray(I.features(frame))
    crop = Frame(*[None if b is None else np.asarray(b)[2:9, 3:15] for b in frame])
    part = np.asarray(I.features(crop))
    np.testing.assert_allclose(part[:-1, :-1], whole[2:8, 3:14], atol=1e-6)


@pytest.mark.parametrize("cfg", [TINY, TINY_UNET], ids=["plain", "unet"])
@pytest.mark.parametrize("hw", [(1, 1), pytest.param((5, 9), marks=pytest.mark.slow)])
def test_inference_on_tiny_and_non_square_frames(hw, cfg):  # non-square: also the tiles test
    frame, _ = _synthetic(*hw)
    out = np.asarray(_jitted_color(_random_model(cfg=cfg), frame))
    assert out.shape == hw + (3,) and np.all(np.isfinite(out))


@pytest.mark.parametrize("mirror", [False, True], ids=["one", "mirrored"])
def test_unet_tiles_start_on_its_pooling_grid(mirror):
    """A U-Net's result depends on where its 2x2 pools fall: tiles start on that grid, and a
    frame whose sides are no multiple of it (odd, non-square) tiled equals it whole, also
    where the mirrored frame is denoised too (``KPCNConfig.mirror``) and the blend weights
    are refitted over a window (``sure_radius``, whose reach counts)."""
    from jaxdenoise import tiles
    cfg = dataclasses.replace(TINY_CLAMPED, mirror=mirror, sure_radius=2 if mirror else 0,
                              sure_ridge=1.0)
    model = _random_model(scale=2.0, cfg=cfg)  # the clamp's reach counts too
    assert model.align == 4
    halo = -(-model.reach // 4) * 4  # the reach on the grid
    frame, _ = _synthetic(2 * halo + 35, 2 * halo + 25)  # room for a window away from borders
    windows = tiles.layout(frame.shape, 9, model.reach, model.align)
    assert all(w.wy % 4 == 0 and w.wx % 4 == 0 for w in windows)
    plan = tiles.plan(model, frame.shape, 9)[0]
    assert (plan.tile, plan.halo) == (12, halo)  # what the windows use
    assert any(0 < w.wy and w.wy + w.size[0] < frame.shape[0] for w in windows)
    whole = np.asarray(tiles.compiled_call(model, jax.tree.map(jnp.asarray, frame)).color)
    tiled = tiles.denoise_tiled(model, frame, 9).color
    np.testing.assert_allclose(tiled, whole, rtol=2e-5, atol=1e-6)


def test_mirrored_model_is_equivariant_under_a_left_right_flip():
    """With ``KPCNConfig.mirror`` denoising the mirrored frame gives the mirrored output (width
    a multiple of the pooling grid). ``mirror_raw`` turns the mirrored frame's raw outputs
    into the frame's own: applied to the frame's images they give exactly the single pass on
    the mirrored frame, flipped back (so its taps are mirrored right), and the ensemble
    applies the mean of both raw outputs."""
    from jaxdenoise.kpcn import inputs
    from jaxdenoise.kpcn.model import apply_predicted, mirror_raw, predict
    cfg = dataclasses.replace(TINY_BLEND, mirror=True)
    model = _random_model(scale=2.0, cfg=cfg)
    frame, _ = _synthetic(8, 12)
    flip = lambda a: None if a is None or np.ndim(a) != 3 else np.ascontiguousarray(  # noqa: E731
        np.asarray(a)[:, ::-1])
    flipped = frame._replace(**{k: flip(getattr(frame, k)) for k in frame._fields})
    out = np.asarray(model(jax.tree.map(jnp.asarray, frame)).color)
    back = np.asarray(model(jax.tree.map(jnp.asarray, flipped)).color)
    np.testing.assert_allclose(back[:, ::-1], out, rtol=1e-5, atol=1e-6)

    one = model.replace(config=dataclasses.replace(cfg, mirror=False))
    raw, raw_flipped = (predict(one, inputs.features(f)[None], 2) for f in (frame, flipped))
    images = inputs.split_images(frame)[0][None]
    rest = (jnp.asarray(frame.albedo)[None], inputs.guides(frame)[None])
    via = np.asarray(apply_predicted(one, mirror_raw(raw_flipped, cfg), images, *rest))[0]
    b = np.asarray(one(jax.tree.map(jnp.asarray, flipped)).color)[:, ::-1]
    np.testing.assert_allclose(via, b, rtol=1e-5, atol=1e-6)
    mean = apply_predicted(one, 0.5 * (raw + mirror_raw(raw_flipped, cfg)), images, *rest)
    np.testing.assert_allclose(out, np.asarray(mean)[0], rtol=1e-5, atol=1e-6)
    a = np.asarray(one(jax.tree.map(jnp.asarray, frame)).color)
    assert np.abs(a - b).max() > 1e-4  # the two orientations differ: the mean does something


def test_sure_blend_shift_fits_the_noisy_light():
    """``sure_blend_shift``: without the ridge the shifted blend equals the noisy light where
    it is one of the two results (weights 0 or 1); no shift where the results agree; with
    the ridge, the window sums of its formula (edge-replicated borders)."""
    from jaxdenoise.kpcn.model import sure_blend_shift
    rng = np.random.default_rng(0)
    dem, asr = rng.uniform(0.1, 2.0, (2, 7, 5, 3)).astype(np.float32)
    beta = 0.7
    blended = beta * dem + (1 - beta) * asr
    for noisy, want in ((asr, 0.0), (dem, 1.0)):
        s = np.asarray(sure_blend_shift(dem - asr, noisy, blended, 2, 0.0))
        np.testing.assert_allclose(beta + s, want, atol=1e-5)
    same = np.asarray(sure_blend_shift(np.zeros_like(dem), asr, asr, 1, 1.0))
    assert np.all(same == 0.0)
    noisy = rng.uniform(0.0, 3.0, dem.shape).astype(np.float32)
    s = np.asarray(sure_blend_shift(dem - asr, noisy, blended, 1, 3.0))[..., 0]
    w = 1.0 / (blended.mean(-1) ** 2 + 0.01)
    d, r = dem - asr, noisy - blended
    pad = lambda a: np.pad(a, 1, mode="edge")  # noqa: E731
    num, dd, rr = (pad(w * np.sum(a * b, -1)) for a, b in ((d, r), (d, d), (r, r)))
    win = lambda a, y, x: a[y:y + 3, x:x + 3].sum()  # noqa: E731
    want = np.array([[win(num, y, x) / (win(dd, y, x) + 3.0 * win(rr, y, x)) for x in range(5)]
                     for y in range(7)])
    np.testing.assert_allclose(s, want, rtol=1e-4)


def test_frame_without_split_or_aovs():
    frame, _ = _synthetic()
    plain = frame._replace(direct=None, indirect=None, direct_variance=None,
                           indirect_variance=None)
    assert np.all(np.isfinite(_random_model()(plain).color))
    from jaxdenoise.frame import FrameError
    with pytest.raises(FrameError, match="normal"):
        _random_model()(frame._replace(normal=None))


def test_a_frame_without_split_is_filtered_as_all_direct():
    """Without the split only the direct image is filtered (and only its outputs of the net's
    last layer computed); the result is the split frame's with a zero indirect image, to float32
    rounding (the smaller product of the last layer may sum in another order)."""
    frame, _ = _synthetic(8, 12)
    plain = frame._replace(direct=None, indirect=None, direct_variance=None,
                           indirect_variance=None)
    split = frame._replace(direct=frame.color, indirect=np.zeros_like(frame.color),
                           direct_variance=frame.variance,
                           indirect_variance=np.zeros_like(frame.variance))
    model = _random_model(cfg=TINY_GUIDED)
    np.testing.assert_allclose(np.asarray(model(plain).color), np.asarray(model(split).color),
                               rtol=1e-6, atol=1e-9)


def test_shipped_model_first_loaded_inside_jit_leaks_no_tracer(render_small):
    """(What the shipped model achieves is tested in test_quality and test_fixture_quality.)"""
    import jax

    assert registry.shipped_path("kpcn").is_file(), "the trained model must ship in the package"
    frame = frame_from_render(render_small(size=(8, 8)))
    registry._shipped.cache_clear()  # the first load happens inside the trace below
    inside = np.asarray(jax.jit(lambda f: registry.load("kpcn")(f).color)(frame))
    assert inside.shape == (8, 8, 3) and np.all(np.isfinite(inside))
    cached = jax.tree.leaves(registry.load("kpcn"))  # the cached model: concrete arrays, the
    fresh = jax.tree.leaves(registry.load_file(registry.shipped_path("kpcn"))[0])  # file's own
    assert not any(isinstance(a, jax.core.Tracer) for a in cached)
    assert len(cached) == len(fresh)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(cached, fresh))


@pytest.mark.slow
def test_1024_inference_within_bounded_memory():
    from jaxdenoise.kpcn.network import KPCNConfig as C
    cfg = C(I.N_FEATURES, guided=True)  # the shipped configuration
    model = _random_model(cfg=cfg)
    frame, _ = _synthetic(1024, 1024)
    fn = jax.jit(lambda d, f: d(f).color)
    compiled = fn.lower(model, frame).compile()
    temp = compiled.memory_analysis().temp_size_in_bytes
    # activations of two conv layers (32 channels) plus the inputs, with headroom
    assert temp < 1024 * 1024 * 4 * 2 * (2 * cfg.width + I.N_FEATURES + cfg.n_out), temp
    out = np.asarray(compiled(model, frame))
    assert out.shape == (1024, 1024, 3) and np.all(np.isfinite(out))


def test_with_guides_keeps_the_net_and_starts_from_its_kernels():
    plain = _random_model(seed=4)
    guided = M.with_guides(plain)
    assert guided.config == TINY_GUIDED and M.with_guides(guided) is guided
    n = len(TINY.dilations)
    x = jax.random.normal(jax.random.PRNGKey(1), (1, 4, 4, I.N_FEATURES))
    from jaxdenoise.kpcn import network as N
    z0, _ = N.kernel_logits(N.forward(plain.weights, x, TINY)[0], TINY)
    z1, bw = N.kernel_logits(N.forward(guided.weights, x, TINY_GUIDED)[0], TINY_GUIDED)
    np.testing.assert_allclose(z0, z1, rtol=1e-6)
    np.testing.assert_allclose(bw, float(jax.nn.softplus(1.0)), rtol=1e-6)
    assert guided.weights[f"w{n}"].shape[-1] == TINY_GUIDED.n_out


def _with_blend_bias(model, value):
    """``model`` (with ``blend``) whose blend output is the constant ``value`` (raw, before the
    sigmoid) at every pixel."""
    from jaxdenoise.kpcn import network as N
    n = N.output_layer(model.config)
    w, b = model.weights[f"w{n}"], model.weights[f"b{n}"]
    per = model.config.per_part
    w = w.reshape(*w.shape[:3], 2, per).at[..., -1].set(0.0).reshape(w.shape)
    b = b.reshape(2, per).at[:, -1].set(value).reshape(-1)
    return model.replace(weights=dict(model.weights, **{f"w{n}": w, f"b{n}": b}))


def test_with_blend_starts_from_the_model_and_blends_linearly():
    """beta -> 1 is the model without the blend; beta = 1/2 is the mean of beta -> 0 and 1."""
    plain = _random_model(seed=5, scale=2.0, cfg=TINY_UNET)
    blend = M.with_blend(plain)
    assert blend.config == TINY_BLEND and M.with_blend(blend) is blend
    frame, _ = _synthetic(8, 12)
    rng = np.random.default_rng(2)
    frame = frame._replace(albedo=np.float32(rng.uniform(0.1, 0.9, frame.albedo.shape)))
    run = lambda m: np.asarray(m(frame).color, np.float64)
    one, zero, half = (run(_with_blend_bias(blend, v)) for v in (40.0, -40.0, 0.0))
    np.testing.assert_allclose(one, run(plain), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(half, (one + zero) / 2, rtol=1e-5, atol=1e-7)
    assert np.abs(one - zero).max() > 1e-2


def test_demodulated_filtering_keeps_texture_and_as_rendered_blurs_it():
    """Constant light on a textured albedo: filtered demodulated it comes back exactly; the
    same kernels on the light as rendered average the texture away."""
    frame, _ = _synthetic(8, 12)
    rng = np.random.default_rng(3)
    albedo = np.float32(rng.uniform(0.1, 0.9, frame.albedo.shape))
    color = np.float32(0.8 * albedo)
    flat = frame._replace(color=color, direct=color, albedo=albedo,
                          normal=np.broadcast_to(np.float32([0, 0, 1]), color.shape),
                          indirect=np.zeros_like(color))
    blend = M.with_blend(_random_model(seed=6, cfg=TINY_UNET))
    demod = np.asarray(_with_blend_bias(blend, 40.0)(flat).color)
    rendered = np.asarray(_with_blend_bias(blend, -40.0)(flat).color)
    np.testing.assert_allclose(demod, color, rtol=1e-5)
    assert np.abs(rendered - color).mean() > 0.02



def test_balanced_loss_is_the_error_left_as_a_fraction_of_the_input_error():
    frame, ref = _synthetic(seed=4)
    arr = _arrays([(frame, ref)])
    model = M.new_model(jax.random.PRNGKey(0), TINY, *T.norm_stats(arr))
    out, noisy, ref_in = T._interiors(model.weights, model, arr, 2)
    np.testing.assert_allclose(noisy[0], frame.color[2:-2, 2:-2], rtol=1e-6)
    np.testing.assert_array_equal(ref_in[0], ref[2:-2, 2:-2])
    expect = float(T.relmse(out, ref_in)) / max(float(T.relmse(noisy, ref_in)), T.BALANCE_FLOOR)
    assert float(T.balanced_loss(model.weights, model, arr, 2)) == pytest.approx(expect, rel=1e-5)
