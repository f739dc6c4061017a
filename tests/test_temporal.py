"""Temporal filtering: reprojection, SVGF accumulation, TAA and the sequence scan.

Sequences are synthetic (jaxdenoise.temporal.synthetic): exact motion vectors and exact
references. Shapes are shared across tests so that each config compiles once.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise.frame import Frame, FrameError
from jaxdenoise.temporal.reproject import (Geometry, ReprojectConfig, reproject,
                                          resample_catmull_rom)
from jaxdenoise.denoiser import Denoised
from jaxdenoise.temporal import SVGF, TAA, Chain
from jaxdenoise.temporal.sequence import filter_sequence, run_sequence, stack_frames
from jaxdenoise.temporal.svgf import SVGFConfig
from jaxdenoise.temporal.synthetic import layered_sequence
from jaxdenoise.temporal.taa import TAAConfig, clip_to_box

H, W, T = 16, 24, 8
ACCUM = SVGFConfig(levels=0, spatial_frames=0, history_cap=1e6)  # temporal part only


def _plain(h, w, **bufs):
    return Geometry(**{k: jnp.asarray(v) for k, v in bufs.items()})


# --- reprojection --------------------------------------------------------------------------

@pytest.mark.parametrize("shift", [(2.0, -1.0), (0.3, -0.6)])
def test_reprojection_exact_for_known_motion(shift):
    """Warp a frame by a known translation and fetch it back through the motion vectors."""
    sx, sy = shift
    ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    # a linear image is reproduced exactly by bilinear taps at sub-pixel shifts; integer
    # shifts reproduce any image
    rng = np.random.default_rng(0)
    prev = (np.stack([0.1 * jj + 0.05 * ii, 1 + 0.02 * ii, 0.3 + 0 * ii], -1)
            if sx % 1 else rng.random((H, W, 3))).astype(np.float32)
    cur = (np.stack([0.1 * (jj + sx) + 0.05 * (ii + sy), 1 + 0.02 * (ii + sy), 0.3 + 0 * ii], -1)
           if sx % 1 else np.roll(prev, (-int(sy), -int(sx)), (0, 1))).astype(np.float32)
    motion = jnp.broadcast_to(jnp.array([sx, sy], jnp.float32), (H, W, 2))
    geom = _plain(H, W, depth=np.ones((H, W, 1), np.float32))
    r = reproject(jnp.asarray(prev), jnp.ones((H, W)), geom, geom, motion,
                  ReprojectConfig(fallback=False))
    inside = ((ii + sy >= 0) & (ii + sy <= H - 1) & (jj + sx >= 0) & (jj + sx <= W - 1))
    np.testing.assert_array_equal(np.asarray(r.valid)[inside], True)
    np.testing.assert_allclose(np.asarray(r.values)[inside], cur[inside], atol=1e-5)
    # entirely off-screen: disoccluded, not clamped to the border
    outside = (ii + sy <= -1) | (ii + sy >= H) | (jj + sx <= -1) | (jj + sx >= W)
    assert outside.any() == (sx % 1 == 0) and not np.asarray(r.valid)[outside].any()
    np.testing.assert_array_equal(np.asarray(r.values)[outside], 0.0)


def _block_frames(dx):
    """Two frames: a near block (depth 2, id 2) on a far wall (depth 10, id 1) moves dx px."""
    depth = np.full((2, H, W, 1), 10.0, np.float32)
    oid = np.ones((2, H, W, 1), np.uint32)
    depth[0, 4:12, 4:12] = depth[1, 4:12, 4 + dx:12 + dx] = 2.0
    oid[0, 4:12, 4:12] = oid[1, 4:12, 4 + dx:12 + dx] = 2
    motion = np.zeros((H, W, 2), np.float32)
    motion[4:12, 4 + dx:12 + dx, 0] = -dx  # block pixels came from dx to the left
    return depth, oid, motion


@pytest.mark.parametrize("fallback", [False, True])
def test_disocclusion_resets_history(fallback):
    depth, oid, motion = _block_frames(5)
    prev, cur = (Geometry(depth=jnp.asarray(depth[t]), objectid=jnp.asarray(oid[t]))
                 for t in (0, 1))
    hist = jnp.full((H, W), 7.0)
    r = reproject(jnp.ones((H, W, 1)), hist, prev, cur, jnp.asarray(motion),
                  ReprojectConfig(fallback=fallback))
    valid = np.asarray(r.valid)
    uncovered = np.zeros((H, W), bool)
    uncovered[4:12, 4:9] = True  # wall pixels the block covered in frame 0
    # the 3x3 fallback may rescue the uncovered pixels next to visible wall, not inner ones
    inner = uncovered.copy()
    if fallback:
        inner[:, 4] = inner[4] = inner[11] = False
    assert not valid[inner].any()
    np.testing.assert_array_equal(np.asarray(r.history_len)[~valid], 0.0)
    assert valid[~uncovered].all()
    np.testing.assert_allclose(np.asarray(r.history_len)[valid], 7.0)


def test_weighted_history_is_below_max_next_to_disocclusion():
    """A pixel whose taps mix an old pixel and a young one gets their weighted mean, not max."""
    geom = Geometry(depth=jnp.ones((H, W, 1)))
    hist = jnp.ones((H, W)).at[:, 10:].set(30.0)
    motion = jnp.broadcast_to(jnp.array([0.5, 0.0]), (H, W, 2))  # taps at columns j, j+1
    w = reproject(jnp.zeros((H, W, 1)), hist, geom, geom, motion, ReprojectConfig())
    m = reproject(jnp.zeros((H, W, 1)), hist, geom, geom, motion,
                  ReprojectConfig(history="max"))
    np.testing.assert_allclose(np.asarray(w.history_len)[:, 9], 15.5)
    np.testing.assert_allclose(np.asarray(m.history_len)[:, 9], 30.0)


# --- accumulation over a sequence ---------------------------------------------------------

@pytest.fixture(scope="module")
def static_seq():
    return layered_sequence(T, H, W, pan=0.0, noise=0.5, seed=1)


@pytest.fixture(scope="module")
def moving_seq():
    return layered_sequence(T, H, W, pan=12.0, noise=0.5, seed=2)


def test_static_camera_converges_to_plain_accumulation(static_seq):
    noisy, _ = static_seq
    accum = SVGF(alpha=0.0, alpha_moments=0.0, config=ACCUM)
    out, states = filter_sequence(accum, noisy, return_states=True)
    assert isinstance(out, Denoised) and out.variance.shape == (T, H, W, 1)
    colors = np.stack([f.color for f in noisy])
    mean = np.cumsum(colors, 0) / np.arange(1, T + 1)[:, None, None, None]
    np.testing.assert_allclose(out.color, mean, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(states.history_len[:, 0, 0], np.arange(1, T + 1))
    # with alpha = 0.2 the weight of the new frame is max(0.2, 1/t): a running mean, then EMA
    out = filter_sequence(accum.replace_parameters(alpha=jnp.float32(0.2)), noisy)
    ema = colors[0]
    for t in range(1, T):
        a = max(0.2, 1.0 / (t + 1))
        ema = a * colors[t] + (1 - a) * ema
    np.testing.assert_allclose(out.color[-1], ema, rtol=1e-4, atol=1e-5)


def test_taa_static_without_clipping_is_plain_accumulation(static_seq):
    noisy, _ = static_seq
    taa = TAA(taa_alpha=0.0, config=TAAConfig(clip="none", tonemap=False, history_cap=1e6))
    out = filter_sequence(taa, noisy)
    colors = np.stack([f.color for f in noisy])
    mean = np.cumsum(colors, 0) / np.arange(1, T + 1)[:, None, None, None]
    np.testing.assert_allclose(out.color, mean, rtol=1e-4, atol=1e-5)


def test_moving_camera_accumulation_reduces_error_and_first_frame_is_finite(moving_seq):
    noisy, refs = moving_seq
    out, states = filter_sequence(SVGF(config=ACCUM), noisy, return_states=True)
    assert np.isfinite(out.color).all()
    # the first frame has no history: output = input, history length 1 everywhere
    np.testing.assert_allclose(out.color[0], noisy[0].color, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(states.history_len[0], 1.0)

    def relmse(x, r):
        return float(np.mean((x - r) ** 2 / (r ** 2 + 0.01)))

    e_in = relmse(noisy[-1].color, refs[-1].color)
    e_out = relmse(out.color[-1], refs[-1].color)
    assert e_out < 0.5 * e_in
    # disoccluded wall pixels behind the moving disc restart their history
    assert (states.history_len[-1] < 2).sum() > 0
    assert (states.history_len[1:] == 1).any()


def test_clip_to_box_moves_outside_points_onto_the_box():
    centre = jnp.zeros((1, 1, 3))
    lo, hi = -jnp.ones((1, 1, 3)), jnp.ones((1, 1, 3))
    inside = jnp.array([[[0.5, -0.2, 0.9]]])
    np.testing.assert_allclose(clip_to_box(inside, centre, lo, hi), inside)
    out = clip_to_box(jnp.array([[[4.0, 2.0, 0.0]]]), centre, lo, hi)
    np.testing.assert_allclose(out, [[[1.0, 0.5, 0.0]]], rtol=1e-6)


def test_taa_clipping_rejects_stale_history():
    """After a sudden change of a static image, clipped TAA follows; unclipped TAA lags."""
    before = [Frame(color=np.full((H, W, 3), 0.2, np.float32),
                    motion=np.zeros((H, W, 2), np.float32))] * 4
    after = [Frame(color=np.full((H, W, 3), 1.0, np.float32),
                   motion=np.zeros((H, W, 2), np.float32))] * 4
    errs = {}
    for clip, space in (("none", "rgb"), ("minmax", "rgb"), ("variance", "rgb"),
                        ("variance", "ycocg")):
        taa = TAA(config=TAAConfig(clip=clip, color_space=space))
        errs[clip, space] = abs(filter_sequence(taa, before + after).color[4, 0, 0, 0] - 1.0)
    assert errs["none", "rgb"] > 0.2
    assert max(errs["minmax", "rgb"], errs["variance", "rgb"], errs["variance", "ycocg"]) < 1e-5


def test_ycocg_clip_box_is_tighter_for_correlated_colours():
    """A neighbourhood whose colours vary only in brightness (a grey ramp): its YCoCg box is
    flat in chroma, so a history of another hue is clipped onto the grey axis; the RGB box of
    the same neighbourhood lets part of the hue through."""
    from jaxdenoise.temporal.taa import _from_space, _to_space, neighbourhood_stats

    ramp = jnp.linspace(0.2, 0.8, 9).reshape(3, 3, 1) * jnp.ones((1, 1, 3))
    hist = jnp.full((3, 3, 3), 0.5).at[..., 0].set(0.7)  # reddish
    out = {}
    for space in ("rgb", "ycocg"):
        x, hsp = _to_space(ramp, space), _to_space(hist, space)
        mean, _, lo, hi = neighbourhood_stats(x)
        out[space] = np.asarray(_from_space(clip_to_box(hsp, mean, lo, hi), space))[1, 1]
    np.testing.assert_allclose(np.asarray(_from_space(_to_space(hist, "ycocg"), "ycocg")), hist,
                               atol=1e-6)
    chroma = {k: np.ptp(v) for k, v in out.items()}  # 0 on the grey axis
    assert chroma["ycocg"] < 1e-6 < 0.05 < chroma["rgb"]


# --- errors, gradients, degenerate sizes --------------------------------------------------

def test_bad_input_is_named(moving_seq):
    noisy, _ = moving_seq
    bad = list(noisy)
    color = bad[3].color.copy()
    color[2, 2, 1] = np.nan
    bad[3] = bad[3]._replace(color=color)
    with pytest.raises(FrameError, match="frame 3: color"):
        filter_sequence(SVGF(config=ACCUM), bad)
    with pytest.raises(FrameError, match="motion"):
        filter_sequence(SVGF(config=ACCUM), [f._replace(motion=None) for f in noisy])
    assert np.isnan(color[2, 2, 1]) and np.isfinite(noisy[3].color).all()  # inputs untouched


def test_one_pixel_zero_albedo_sequence_is_finite():
    frames = [Frame(color=np.full((1, 1, 3), 0.5 * t, np.float32),
                    albedo=np.zeros((1, 1, 3), np.float32),
                    motion=np.zeros((1, 1, 2), np.float32)) for t in range(3)]
    out = filter_sequence(Chain((SVGF(config=ACCUM), TAA())), frames)
    assert np.isfinite(out.color).all() and np.isfinite(out.variance).all()


def test_svgf_with_atrous_is_finite_beats_accumulation_and_is_differentiable(moving_seq):
    """The full SVGF step (7x7 variance estimate, a-trous, feedback of level 0) then TAA on a
    short sequence: finite from the first frame on, SVGF better than accumulation alone, and
    finite gradients in the alphas and the filter's parameters. Two levels keep the compilation
    short."""
    noisy, refs = moving_seq
    svgf = SVGF(alpha=0.3, config=SVGFConfig(levels=2, feedback_level=0))
    # alphas above 1/history for most frames, so that max(alpha, 1/h) depends on them
    chain = Chain((svgf, TAA(taa_alpha=0.3)))
    frames = stack_frames(noisy)
    ref = jnp.stack([jnp.asarray(r.color) for r in refs])

    def loss(d):
        out = run_sequence(d, frames)
        return jnp.mean((out.color - ref) ** 2 / (ref ** 2 + 0.01)), out

    (_, out), g = jax.value_and_grad(loss, has_aux=True)(chain)
    assert np.isfinite(np.asarray(out.color)).all()
    assert np.isfinite(np.asarray(out.variance)).all() and (np.asarray(out.variance) >= 0).all()
    acc = filter_sequence(SVGF(config=ACCUM), noisy).color

    def relmse(x):
        return np.mean((np.asarray(x) - np.asarray(ref)) ** 2 / (np.asarray(ref) ** 2 + 0.01))

    assert relmse(filter_sequence(svgf, noisy).color) < 0.7 * relmse(acc)
    g = g.parameters()
    for k in ("alpha", "alpha_moments", "sigma_l", "sigma_n", "sigma_z", "taa_alpha",
              "taa_gamma"):
        assert np.isfinite(g[k]), k
    for k in ("alpha", "sigma_l", "taa_alpha", "taa_gamma"):
        assert g[k] != 0, k


def test_catmull_rom_history_is_exact_for_quadratics_and_stops_at_edges():
    ii, jj = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")

    def f(y, x):
        return 0.3 * x + 0.1 * y + 0.02 * x * x - 0.01 * y * y + 0.005 * x * y

    prev = jnp.asarray(np.repeat(f(ii, jj)[..., None], 3, -1), jnp.float32)
    motion = jnp.broadcast_to(jnp.array([0.3, -0.45], jnp.float32), (H, W, 2))
    depth = np.ones((H, W, 1), np.float32)
    geom = Geometry(depth=jnp.asarray(depth))
    fallback = jnp.full((H, W, 3), -1.0)
    out = np.asarray(resample_catmull_rom(prev, motion, fallback, geom, geom))
    inside = (ii >= 2) & (ii < H - 1) & (jj >= 1) & (jj < W - 2)  # all 16 taps on screen
    np.testing.assert_allclose(out[inside, 0], f(ii - 0.45, jj + 0.3)[inside], atol=1e-4)
    np.testing.assert_array_equal(out[~inside], -1.0)
    # a depth edge inside the 4x4 footprint: the bilinear fallback is kept
    depth[:, 12:] = 5.0
    far = Geometry(depth=jnp.asarray(depth))
    out = np.asarray(resample_catmull_rom(prev, motion, fallback, far, geom))
    np.testing.assert_array_equal(out[:, 10:], -1.0)  # taps j-1..j+2 reach column 12
    np.testing.assert_allclose(out[inside & (jj < 10), 0], f(ii - 0.45, jj + 0.3)[inside & (jj < 10)],
                               atol=1e-4)


@pytest.mark.slow
def test_study_quick_runs(tmp_path):
    """python -m studies.temporal --quick on the synthetic sequence writes its report."""
    from studies import temporal

    temporal.main(["--quick", "--scenes", "synthetic", "--out", str(tmp_path)])
    text = (tmp_path / "temporal_quick.md").read_text()
    assert "SVGF + TAA" in text and (tmp_path / "temporal_quick_synthetic_frames.png").exists()


def test_taa_unjitter_puts_jittered_frames_back_on_the_pixel_grid():
    """A static linear ramp rendered with the Halton jitter (pixel q sees the image at
    q + jitter): un-jittered TAA returns the ramp at the pixel centres in every frame, the
    plain blend of the jittered frames is off by the mean jitter so far."""
    from jaxdenoise.temporal.taa import unjitter
    from tracer import halton_jitter

    ii, jj = np.meshgrid(np.arange(H, dtype=np.float32), np.arange(W, dtype=np.float32),
                         indexing="ij")

    def ramp(dx, dy):
        x, y = jj + dx, ii + dy
        return np.stack([0.02 * x + 0.01 * y + 0.1, 0.3 + 0.01 * y, 0.2 + 0.005 * x], -1)

    jitter = np.array([halton_jitter(k) for k in range(T)], np.float32)
    frames = [Frame(color=ramp(*j).astype(np.float32), motion=np.zeros((H, W, 2), np.float32),
                    jitter=j) for j in jitter]
    inner = (slice(1, -1), slice(1, -1))  # the edge clamp breaks linearity at the border
    np.testing.assert_allclose(np.asarray(unjitter(jnp.asarray(frames[0].color),
                                                   jnp.zeros(2)))[inner], frames[0].color[inner])
    np.testing.assert_allclose(np.asarray(unjitter(jnp.asarray(frames[3].color),
                                                   jnp.asarray(jitter[3])))[inner],
                               ramp(0, 0)[inner], atol=1e-5)
    outs = {}
    for mode in ("bilinear", "none"):
        taa = TAA(config=TAAConfig(clip="none", tonemap=False, unjitter=mode))
        outs[mode] = filter_sequence(taa, frames).color
    np.testing.assert_allclose(outs["bilinear"][:, 1:-1, 1:-1], np.broadcast_to(
        ramp(0, 0)[inner], (T, H - 2, W - 2, 3)), atol=1e-5)
    assert np.abs(outs["none"][0] - ramp(0, 0))[inner].max() > 1e-3
    with pytest.raises(FrameError, match="jitter must be"):
        filter_sequence(TAA(), [f._replace(jitter=np.float32([1.5, 0])) for f in frames])
