"""Denoising by tiles with a halo (jaxdenoise.tiles): the whole frame's result, for every
registered method, on non-square frames whose tiles are much smaller than the frame.

Each method compiles twice (the whole frame, and its one window shape); the frame is the
smallest on which some window touches no border: 40x56 for the reach of the bilateral
filters and the MLP, larger for a-trous, SVGF and KPCN, whose reach is 31-62 pixels.
"""
from pathlib import Path

import jax
import numpy as np
import pytest

from guided_frames import guided_frame
from jaxdenoise import api, registry, tiles
from jaxdenoise.classical import Gaussian
from jaxdenoise.frame import SAMPLE_WIDTH, Frame
from jaxdenoise.temporal import SVGF

FIX = Path(__file__).parent / "fixtures"


def _whole(denoiser, frame):
    return jax.tree.map(np.asarray, tiles.compiled_call(denoiser,
                                                        jax.tree.map(jax.numpy.asarray, frame)))


def _interior(windows, shape):
    """Whether some window touches no border of the image."""
    return any(w.wy > 0 and w.wx > 0 and w.wy + w.size[0] < shape[0]
               and w.wx + w.size[1] < shape[1] for w in windows)


def test_layout_partitions_the_frame_and_keeps_a_halo_or_the_border():
    shape, tile, halo = (40, 56), 8, 5
    windows = tiles.layout(shape, tile, halo)
    assert {w.size for w in windows} == {(18, 18)}
    count = np.zeros(shape, int)
    for w in windows:
        count[w.y0:w.y1, w.x0:w.x1] += 1
        (h, ww) = w.size
        assert 0 <= w.wy and w.wy + h <= shape[0] and 0 <= w.wx and w.wx + ww <= shape[1]
        # every output pixel has `halo` pixels of the window around it, or the image border
        assert w.y0 - w.wy >= halo or w.wy == 0
        assert w.wy + h - w.y1 >= halo or w.wy + h == shape[0]
        assert w.x0 - w.wx >= halo or w.wx == 0
        assert w.wx + ww - w.x1 >= halo or w.wx + ww == shape[1]
    assert np.all(count == 1) and _interior(windows, shape)
    # a side shorter than a window: one window of the whole side
    assert {w.size for w in tiles.layout((10, 56), 8, 5)} == {(10, 18)}
    with pytest.raises(tiles.TileError, match="tile must be"):
        tiles.layout(shape, 0, 5)
    with pytest.raises(tiles.TileError, match="align must be"):
        tiles.layout(shape, 8, 5, align=0)


def test_crop_cuts_every_buffer_and_keeps_the_jitter():
    h, w = 12, 20
    rng = np.random.default_rng(0)
    fields = {n: rng.random((h, w, c)).astype(np.float32) for n, c in
              (("color", 3), ("albedo", 3), ("normal", 3), ("depth", 1), ("variance", 1),
               ("direct", 3), ("indirect", 3), ("direct_variance", 1), ("indirect_variance", 1),
               ("motion", 2), ("roughness", 1))}
    frame = Frame(**fields, objectid=np.arange(h * w, dtype=np.uint32).reshape(h, w, 1),
                  jitter=np.array([0.25, -0.5], np.float32),
                  samples=rng.random((h, w, 2, SAMPLE_WIDTH)).astype(np.float32))
    win = tiles.layout((h, w), 4, 2)[5]
    cut = tiles.crop(frame, win)
    for name, a in frame._asdict().items():
        b = getattr(cut, name)
        if name == "jitter":
            assert b is a
        else:
            assert np.array_equal(b, a[win.wy:win.wy + 8, win.wx:win.wx + 8]), name


# the multi-level filters need 256x272 frames for their 62-pixel reach, the layer-embedding
# model 176x192 frames with samples: two more compilations of a large frame each, so they run
# with the slow tests (the mechanism is the same for all; test_layer_embedding tiles a tiny one)
WIDE = ("atrous", "svgf_spatial", "layer_embedding")


def _with_samples(frame, spp=2, seed=3):
    """``frame`` with random per-sample buffers (unit normals, positive depths)."""
    from jaxdenoise.frame import SAMPLE_WIDTH, sample_slices

    rng = np.random.default_rng(seed)
    h, w = frame.shape
    s = rng.random((h, w, spp, SAMPLE_WIDTH)).astype(np.float32)
    sl = sample_slices()
    n = s[..., sl["normal"]] - 0.5
    s[..., sl["normal"]] = n / np.linalg.norm(n, axis=-1, keepdims=True)
    s[..., sl["depth"]] += 1.0
    return frame._replace(samples=s)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in WIDE else n
                                  for n in registry.names()])
def test_tiled_equals_untiled(name):
    d = registry.load(name)
    tile = max(8, d.reach)
    h = max(40, 2 * (d.reach + tile) + 8)
    frame = guided_frame(h, h + 16, seed=1)
    if "samples" in d.needs:
        frame = _with_samples(frame)
    assert _interior(tiles.layout(frame.shape, tile, d.reach), frame.shape)
    ref = _whole(d, frame)
    out = tiles.denoise_tiled(d, frame, tile)
    assert out.color.shape == ref.color.shape
    np.testing.assert_allclose(out.color, ref.color, rtol=2e-5, atol=1e-6)
    assert (out.variance is None) == (ref.variance is None)
    if ref.variance is not None:
        np.testing.assert_allclose(out.variance, ref.variance, rtol=2e-5, atol=1e-9)


def test_a_halo_below_the_reach_leaves_seams():
    d = Gaussian(sigma_s=2.0)
    frame = guided_frame(40, 56, seed=1)
    ref = _whole(d, frame)
    np.testing.assert_allclose(tiles.denoise_tiled(d, frame, 8).color, ref.color, rtol=2e-5,
                               atol=1e-6)
    short = tiles.denoise_tiled(d, frame, 8, halo=d.reach - 1).color
    assert np.max(np.abs(short - ref.color) / (np.abs(ref.color) + 1e-3)) > 1e-3


def test_per_pixel_parameter_maps_are_cut_with_the_frame():
    frame = guided_frame(40, 56, seed=2)
    sigma = np.linspace(0.5, 3.0, 40 * 56, dtype=np.float32).reshape(40, 56)
    d = Gaussian().with_parameters(sigma_s=sigma)
    np.testing.assert_allclose(tiles.denoise_tiled(d, frame, 8).color, _whole(d, frame).color,
                               rtol=2e-5, atol=1e-6)


def test_the_estimated_variance_is_tiled_with_the_frame():
    # a frame without a variance, for a method that reads one, gets an estimate: by tiles when
    # the method runs by tiles (within float32 rounding, amplified by the moments' difference)
    frame = guided_frame(40, 56, seed=3)._replace(variance=None)
    mlp = registry.load("mlp")
    whole, notes = api.complete(frame, mlp, tile=0)
    tiled, _ = api.complete(frame, mlp, tile=8)
    assert notes and whole.variance.shape == (40, 56, 1)
    np.testing.assert_allclose(tiled.variance, whole.variance, rtol=1e-4,
                               atol=1e-6 * whole.variance.max())


def test_plan_tiles_large_frames_only_and_never_a_global_denoiser():
    d = Gaussian()
    n = int(np.sqrt(tiles.AUTO_PIXELS))
    assert tiles.plan(d, (n, n))[0] is None
    p, line = tiles.plan(d, (n + 1, n))
    assert p.tile == tiles.TILE and p.halo == d.reach and line.startswith("tiled: ")
    assert tiles.plan(d, (4 * n, n), 0)[0] is None
    assert tiles.plan(d, (40, 56), 8)[0].count == 35
    assert tiles.plan(d, (10, 12), 8)[0] is None                   # one window covers it
    assert SVGF().reach is None and tiles.plan(SVGF(), (4 * n, n))[0] is None
    with pytest.raises(tiles.TileError, match="no reach"):
        tiles.denoise_tiled(SVGF(), guided_frame(8, 8), 4)


def test_cli_tile_option(tmp_path, capsys, monkeypatch):
    from jaxdenoise.cli import build_parser, main
    from jaxdenoise.io import read_exr

    monkeypatch.setenv("JAXDENOISE_NO_CACHE", "1")
    src = FIX / "cycles_32x24.exr"
    outs = {}
    for tile in (0, 8):
        out = tmp_path / f"t{tile}.exr"
        assert main(["denoise", str(src), "-o", str(out), "--method", "bilateral",
                     "--tile", str(tile)]) == 0
        outs[tile] = read_exr(out)[0]
        text = capsys.readouterr().out
        assert ("untiled (tiling off)" if tile == 0 else
                "tiled: 12 tiles of 8x8 (+3 px halo: windows 14x14)") in text
    for c in "RGB":
        np.testing.assert_allclose(outs[8][c], outs[0][c], rtol=2e-5, atol=1e-6)
    assert main(["denoise", str(src), "-o", str(tmp_path / "x.exr"), "--tile", "-1"]) == 2
    assert "tile must be >= 1" in capsys.readouterr().err
    sub = build_parser()._subparsers._group_actions[0].choices["denoise"]
    assert f"{tiles.TILE}-pixel tiles above {int(np.sqrt(tiles.AUTO_PIXELS))}x" in " ".join(
        sub.format_help().split())
