import numpy as np
import pytest

from jaxdenoise.frame import (Frame, FrameError, frame_from_channels, frame_to_channels,
                              validate_frame)
from jaxdenoise.io import ExrError, read_exr, write_exr, write_png


def _channels(h=5, w=7, seed=0):
    rng = np.random.default_rng(seed)
    ch = {n: rng.random((h, w)).astype(np.float32) * 1e3 for n in ("R", "G", "B", "depth.Z")}
    n = rng.normal(size=(h, w, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    ch.update({f"normal.{a}": n[..., i] for i, a in enumerate("XYZ")})
    ch["objectid.ID"] = rng.integers(0, 2**32 - 1, (h, w), dtype=np.uint32)
    ch["custom.A"] = rng.random((h, w)).astype(np.float16)
    return ch


def test_exr_round_trip_is_exact_and_keeps_header(tmp_path):
    ch = _channels()
    before = {k: v.copy() for k, v in ch.items()}
    header = {"spp": 4, "seed": 7, "scene": "cornell", "fov": 39.3,
              "camera_origin": np.array([0.0, 1.0, 6.8], np.float32)}
    write_exr(tmp_path / "a.exr", ch, header)
    for k in ch:  # the writer must not touch the caller's arrays
        assert np.array_equal(ch[k], before[k])
    got, got_header = read_exr(tmp_path / "a.exr")
    assert set(got) == set(ch)
    for k in ch:
        assert got[k].dtype == ch[k].dtype and np.array_equal(got[k], ch[k]), k
    assert got_header["spp"] == 4 and got_header["scene"] == "cornell"
    assert got_header["fov"] == pytest.approx(39.3, rel=1e-6)
    assert np.allclose(got_header["camera_origin"], [0, 1, 6.8])


def test_exr_errors_name_the_problem(tmp_path):
    with pytest.raises(ExrError, match="no such file"):
        read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_bytes(b"not an exr")
    with pytest.raises(ExrError, match="not a readable EXR"):
        read_exr(tmp_path / "junk.exr")
    with pytest.raises(ExrError, match="one shape"):
        write_exr(tmp_path / "b.exr", {"R": np.zeros((2, 2)), "G": np.zeros((2, 3))})
    with pytest.raises(ExrError, match="does not exist"):
        write_exr(tmp_path / "nodir" / "b.exr", {"R": np.zeros((2, 2))})


def test_frame_channels_round_trip_and_validation():
    ch = _channels()
    f = frame_from_channels(ch)
    assert f.present() == ("color", "normal", "depth", "objectid")
    assert f.color.shape == (5, 7, 3) and f.objectid.dtype == np.uint32
    back = frame_to_channels(f)
    for k, v in back.items():
        assert np.array_equal(v, ch[k])
    validate_frame(f)
    with pytest.raises(FrameError, match="albedo"):
        f.require("albedo")
    with pytest.raises(FrameError, match="missing channel"):
        frame_from_channels({"R": ch["R"], "G": ch["G"], "B": ch["B"], "normal.X": ch["R"]})
    with pytest.raises(FrameError, match="no colour"):
        frame_from_channels({"depth.Z": ch["R"]})
    bad = f._replace(depth=np.full((5, 6, 1), 1.0, np.float32))
    with pytest.raises(FrameError, match="depth is 5x6"):
        validate_frame(bad)
    nan = f._replace(color=np.where(np.eye(5, 7, dtype=bool)[..., None], np.nan, f.color))
    with pytest.raises(FrameError, match="NaN or Inf"):
        validate_frame(nan)
    neg = f._replace(variance=-np.ones((5, 7, 1), np.float32))
    with pytest.raises(FrameError, match="negative"):
        validate_frame(neg)
    with pytest.raises(FrameError, match="unit length"):
        validate_frame(f._replace(normal=f.normal * 2))


def test_png_writer(tmp_path):
    img = (np.arange(3 * 4 * 3) % 256).astype(np.uint8).reshape(3, 4, 3)
    write_png(tmp_path / "a.png", img)
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from PIL import Image
    rgba = img[..., [0, 1, 2, 0]]
    for name, pixels in (("a.png", img), ("g.png", img[..., 0]), ("rgba.png", rgba)):
        write_png(tmp_path / name, pixels)
        assert np.array_equal(np.asarray(Image.open(tmp_path / name)), pixels)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "g.png", "rgba.png"]
    with pytest.raises(ValueError, match="uint8"):
        write_png(tmp_path / "b.png", img.astype(np.float32))


def test_multipart_exr_parts_are_merged(tmp_path):
    import OpenEXR

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    head = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = tmp_path / "parts.exr"
    OpenEXR.File([OpenEXR.Part(dict(head, renderer="x"), {"L.C.R": a}, name="L.C"),
                  OpenEXR.Part(dict(head), {"L.D.Z": a + 1}, name="L.D")]).write(str(path))
    channels, header = read_exr(path)
    assert set(channels) == {"L.C.R", "L.D.Z"}
    assert np.array_equal(channels["L.D.Z"], a + 1)
    assert header["renderer"] == "x" and "name" not in header
    OpenEXR.File([OpenEXR.Part(dict(head), {"R": a}, name="one"),
                  OpenEXR.Part(dict(head), {"R": a}, name="two")]).write(str(path))
    with pytest.raises(ExrError, match="'R' appears in more than one part"):
        read_exr(path)
