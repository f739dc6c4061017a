"""Per-sample output: ``tracer.render(samples=True)``, ``tracer render --samples`` and
``jaxdenoise.samples.read_samples``."""

import importlib

import numpy as np
import pytest

import tracer
from jaxdenoise.frame import frame_from_render
from jaxdenoise.readers import ReadError, read_frame
from jaxdenoise.samples import read_samples
from tracer.cli import main
from tracer.exr import read_exr, write_exr
from tracer.integrator import MISS_DEPTH
from tracer.samples import MAX_SAMPLES, SAMPLE_CHANNELS, samples_path
from tracer.scenes import get_scene

H, W, S = 6, 8, 4
AVERAGED = ("color", "direct", "indirect", "albedo", "depth", "roughness")
render_module = importlib.import_module("tracer.render")


@pytest.fixture(scope="module")
def pair():
    """The same render without and with samples (cornell, 8x6, 4 spp, seed 3)."""
    kw = dict(spp=S, width=W, height=H, seed=3)
    return tracer.render("cornell", **kw), tracer.render("cornell", samples=True, **kw)


def same_samples(a, b):
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in a._fields)


def test_shapes_and_pixel_buffers_unchanged(pair):
    plain, with_samples = pair
    assert plain.samples is None
    s = with_samples.samples
    for field, names in SAMPLE_CHANNELS.items():
        buf = getattr(s, field)
        assert buf.shape == (H, W, S, len(names)) and buf.dtype == np.float32, field
    assert s.spp == S
    assert plain.buffers.keys() == with_samples.buffers.keys()
    for k, buf in plain.buffers.items():
        assert np.array_equal(buf, with_samples.buffers[k]), k  # bit for bit
        assert buf.dtype == with_samples.buffers[k].dtype


def test_sample_means_are_the_pixel_buffers(pair):
    r = pair[1]
    s = r.samples
    assert np.array_equal(s.color, s.direct + s.indirect)
    for field in AVERAGED:
        mean = getattr(s, field).astype(np.float64).mean(axis=2)
        ref = r.buffers[field]
        np.testing.assert_allclose(mean, ref, rtol=2e-7, atol=1e-8, err_msg=field)
    n = s.normal.astype(np.float64).sum(axis=2)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
    np.testing.assert_allclose(n, r.buffers["normal"], atol=1e-6)
    assert np.ptp(s.color, axis=2).max() > 0  # the samples differ: not the pixel mean copied


def test_same_seed_same_samples_whatever_the_blocks(pair, monkeypatch):
    ref = pair[1].samples
    again = tracer.render("cornell", spp=S, width=W, height=H, seed=3, samples=True, threads=1)
    assert same_samples(ref, again.samples)
    other = tracer.render("cornell", spp=S, width=W, height=H, seed=4, samples=True)
    assert not np.array_equal(ref.color, other.samples.color)
    # many blocks of 4 pixels, two samples per batch, on two pipelines: same paths
    monkeypatch.setattr(render_module, "BATCH_PATHS", 8)
    monkeypatch.setattr(render_module, "SAMPLES_PER_BATCH", 2)
    assert len(render_module.pixel_blocks(H * W, S, 2)) > 2
    split = tracer.render("cornell", spp=S, width=W, height=H, seed=3, samples=True, threads=2)
    assert same_samples(ref, split.samples)


def test_pool_keeps_samples_across_renders(pair, monkeypatch):
    monkeypatch.setattr(render_module, "BATCH_PATHS", 8)
    monkeypatch.setattr(render_module, "SAMPLES_PER_BATCH", 2)
    sc = get_scene("cornell")
    with tracer.Pipelines(sc, 2) as pool:
        plain = tracer.render(sc, spp=S, width=W, height=H, seed=3, pool=pool)
        first = tracer.render(sc, spp=S, width=W, height=H, seed=3, pool=pool, samples=True)
        more = tracer.render(sc, spp=2 * S, width=W, height=H, seed=3, pool=pool, samples=True)
    assert plain.samples is None
    assert same_samples(pair[1].samples, first.samples)
    # the first S of 2S samples are the same paths
    assert np.array_equal(more.samples.color[:, :, :S], first.samples.color)
    np.testing.assert_allclose(more.samples.color.astype(np.float64).mean(axis=2),
                               more.buffers["color"], rtol=2e-7, atol=1e-8)


def test_offsets_place_each_camera_ray():
    """A ray through (x + offset) of the jittered camera hits at the sample's depth."""
    r = tracer.render("cornell", spp=S, width=W, height=H, seed=1, frame=1, jitter=True,
                      samples=True)
    off = r.samples.offset
    assert off.min() >= 0 and off.max() < 1 and np.ptp(off) > 0.5
    sc = get_scene("cornell")
    cam = sc.camera(1, True)
    y, x = np.mgrid[0:H, 0:W]
    px = (x[:, :, None] + off[..., 0]).ravel()
    py = (y[:, :, None] + off[..., 1]).ravel()
    o, d = cam.rays(px, py, W, H)
    hit = sc.embree().run(o, d, output=1)
    depth = np.where(hit["primID"] >= 0, cam.depth((o + hit["tfar"][:, None] * d).T), MISS_DEPTH)
    np.testing.assert_allclose(depth, r.samples.depth.ravel(), rtol=1e-4)


def test_refused_above_the_bound_before_tracing(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("tracing started")
    monkeypatch.setattr(importlib.import_module("tracer.workers"), "trace", refuse)
    with pytest.raises(ValueError, match="samples=True at 4096x4096 and 2 spp .* more than the "
                                         f"limit of {MAX_SAMPLES}"):
        tracer.render("cornell", spp=2, width=4096, height=4096, samples=True)
    with pytest.raises(ValueError, match="samples must be True or False"):
        tracer.render("cornell", spp=2, width=4, height=4, samples="yes")
    with pytest.raises(ValueError, match="render_cached keeps no per-sample output"):
        tracer.render_cached("cornell", cache_dir="unused", spp=2, width=4, height=4,
                             samples=True)


def test_exr_round_trip(pair, tmp_path):
    r = pair[1]
    before = [np.array(a) for a in r.samples]
    r.write(tmp_path / "c.exr")
    assert all(np.array_equal(a, b) for a, b in zip(before, r.samples))  # not modified
    side = samples_path(tmp_path / "c.exr")
    assert side.name == "c.samples.exr" and side.is_file()
    for path in (tmp_path / "c.exr", side):
        got = read_samples(path)
        assert got.path == side and same_samples(got.samples, r.samples)
        assert got.header["samples"] == S
    # the main file is the render's as before, readable as a Frame
    channels, header = read_exr(tmp_path / "c.exr")
    assert header["sample_file"] == side.name and not any(c.startswith("s0.") for c in channels)
    loaded = read_frame(tmp_path / "c.exr")
    np.testing.assert_array_equal(loaded.frame.color, frame_from_render(r).color)


def test_cli_writes_samples(tmp_path, capsys):
    out = tmp_path / "cli.exr"
    argv = ["render", "cornell", "--spp", "2", "--width", "4", "--height", "3", "--seed", "2",
            "-o", str(out)]
    assert main(argv + ["--samples"]) == 0
    assert "cli.samples.exr" in capsys.readouterr().out
    r = tracer.render("cornell", spp=2, width=4, height=3, seed=2, samples=True)
    assert same_samples(read_samples(out).samples, r.samples)
    assert main(["render", "cornell", "--spp", "2", "--width", "8192", "--height", "2048",
                 "--samples", "-o", str(tmp_path / "big.exr")]) == 2
    assert "more than the limit" in capsys.readouterr().err


@pytest.fixture(scope="module")
def written(pair, tmp_path_factory):
    """(channels, header) of the pair's sample file, for making bad files from."""
    folder = tmp_path_factory.mktemp("samples")
    pair[1].write(folder / "c.exr")
    return read_exr(samples_path(folder / "c.exr"))


def _bad(tmp_path, written, drop=(), change=None, header=None):
    channels, hdr = written
    channels = {k: v for k, v in channels.items() if k not in drop}
    channels.update(change or {})
    path = tmp_path / "bad.samples.exr"
    write_exr(path, channels, dict(hdr, **(header or {})))
    return path


def test_read_errors(pair, written, tmp_path):
    plain = tmp_path / "plain.exr"
    pair[0].write(plain)
    with pytest.raises(ReadError, match="no per-sample channels .* plain.samples.exr"):
        read_samples(plain)
    with pytest.raises(ReadError, match="no such file"):
        read_samples(tmp_path / "missing.exr")
    with pytest.raises(ReadError, match="sample s2 has other channels than s0 .*depth.Z"):
        read_samples(_bad(tmp_path, written, drop=["s2.depth.Z"]))
    gap = [n for n in written[0] if n.startswith("s1.")]
    with pytest.raises(ReadError, match="not 0 .. 2: missing s1"):
        read_samples(_bad(tmp_path, written, drop=gap))
    with pytest.raises(ReadError, match="declares 5 samples, the channels hold 4"):
        read_samples(_bad(tmp_path, written, header={"samples": 5}))
    nan = written[0]["s1.R"].copy()
    nan[2, 3] = np.nan
    with pytest.raises(ReadError, match="color has NaN or Inf in 1 sample"):
        read_samples(_bad(tmp_path, written, change={"s1.R": nan}))
    rough = [n for n in written[0] if n.endswith("normal.Y")]
    with pytest.raises(ReadError, match="normal lacks channel.*normal.Y"):
        read_samples(_bad(tmp_path, written, drop=rough))
    with pytest.raises(ReadError, match="more than the limit of 100 samples"):
        read_samples(_bad(tmp_path, written), max_samples=100)


def test_stale_sample_file_is_refused(pair, tmp_path):
    pair[1].write(tmp_path / "c.exr")
    other = tracer.render("cornell", spp=S, width=W, height=H, seed=9, samples=True)
    other.write(tmp_path / "d.exr")
    samples_path(tmp_path / "d.exr").replace(samples_path(tmp_path / "c.exr"))
    with pytest.raises(ReadError, match="not the sample file of .*c.exr.*seed \\(9 against 3\\)"):
        read_samples(tmp_path / "c.exr")


def test_frame_carries_samples(pair):
    from jaxdenoise.frame import SAMPLE_WIDTH, FrameError, sample_slices, validate_frame

    r = pair[1]
    f = validate_frame(frame_from_render(r))
    assert f.samples.shape == (H, W, S, SAMPLE_WIDTH) and frame_from_render(pair[0]).samples is None
    for field, sl in sample_slices().items():
        assert np.array_equal(f.samples[..., sl], getattr(r.samples, field)), field
    with pytest.raises(FrameError, match="samples must be \\(H, W, S, 19\\)"):
        validate_frame(f._replace(samples=f.samples[..., :5]))
    bad = f.samples.copy()
    bad[0, 0, 0, 0] = np.inf
    with pytest.raises(FrameError, match="samples has 1 NaN or Inf"):
        validate_frame(f._replace(samples=bad))
