"""The reader on real EXRs from Blender Cycles and Mitsuba 3 (tests/fixtures/, made by the
scripts beside them) and on the tracer's channel names."""
from pathlib import Path

import numpy as np
import pytest

from jaxdenoise.frame import CHANNELS, frame_to_channels
from jaxdenoise.io import read_exr, write_exr
from jaxdenoise.readers import ReadError, find_fields, read_frame

FIX = Path(__file__).parent / "fixtures"


def test_cycles_multilayer_maps_denoising_passes_and_clamps_albedo():
    raw, _ = read_exr(FIX / "cycles_32x24.exr")
    before = {k: v.copy() for k, v in raw.items()}
    got = read_frame(FIX / "cycles_32x24.exr")
    f = got.frame
    assert got.renderer == "Blender Cycles"
    assert f.present() == ("color", "albedo", "normal", "depth")
    assert f.shape == (24, 32)
    assert np.array_equal(f.color[..., 0], raw["RenderLayer.Combined.R"])
    assert np.array_equal(f.depth[..., 0], raw["RenderLayer.Denoising Depth.Z"])
    # Cycles' denoising albedo holds radiance behind the mirror sphere: clamped and counted.
    a = raw["RenderLayer.Denoising Albedo.G"]
    n_over = int((np.stack([raw[f"RenderLayer.Denoising Albedo.{c}"] for c in "RGB"], -1)
                  > 1).any(-1).sum())
    assert a.max() > 1 and n_over > 0
    assert f.albedo.min() >= 0 and f.albedo.max() <= 1
    assert any(f"clamped to [0, 1] in {n_over} pixel" in n for n in got.notes)
    length = np.linalg.norm(f.normal, axis=-1)
    assert np.allclose(length[length > 0], 1, atol=1e-5)
    # the channels handed back are the file's own, untouched (alpha included)
    assert set(got.channels) == set(raw) and "RenderLayer.Combined.A" in got.channels
    assert all(np.array_equal(got.channels[k], before[k]) for k in raw)
    text = "\n".join(got.describe())
    assert "albedo" in text and "RenderLayer.Denoising Normal.X/Y/Z" in text


def test_cycles_any_view_layer_name():
    got = read_frame(FIX / "cycles_view_layer_16x16.exr")
    assert got.frame.present() == ("color", "albedo", "normal", "depth")
    assert got.sources["color"][0] == "My Layer.Combined.R"
    # the Denoising passes win over the plain Normal / Z passes also in the file
    assert got.sources["normal"][0] == "My Layer.Denoising Normal.X"
    with pytest.raises(ReadError, match="no view layer 'Other'.*My Layer"):
        read_frame(FIX / "cycles_view_layer_16x16.exr", layer="Other")


def test_cycles_two_view_layers():
    got = read_frame(FIX / "cycles_two_layers_16x16.exr")
    assert got.sources["color"][0] == "Back.Combined.R"     # the first by name
    assert any("view layer 'Back' used (others: Front" in n for n in got.notes)
    front = read_frame(FIX / "cycles_two_layers_16x16.exr", layer="Front")
    assert all(c.startswith("Front.") for names in front.sources.values() for c in names)
    assert front.frame.present() == ("color", "albedo", "normal", "depth")


def test_cycles_blender5_multipart_file():
    # Blender 5 writes one part per pass; reading only the first part found colour alone.
    import OpenEXR

    path = FIX / "cycles5_multipart_16x16.exr"
    parts = OpenEXR.File(str(path), separate_channels=True).parts
    assert len(parts) == 4
    got = read_frame(path)
    assert got.renderer == "Blender Cycles"
    assert got.frame.present() == ("color", "albedo", "normal", "depth")
    assert got.sources["depth"] == ("ViewLayer.Denoising Depth.Z",)
    for part in parts:  # every channel of every part, as the file holds it
        for name, ch in part.channels.items():
            assert np.array_equal(got.channels[name], ch.pixels)
    assert np.array_equal(got.frame.color[..., 1], got.channels["ViewLayer.Combined.G"])
    assert "name" not in got.header and got.header["Software"].startswith("Blender 5")


@pytest.mark.parametrize("name, fields", [
    ("mitsuba_aov_24x24.exr", ("color", "albedo", "normal", "depth")),
    ("mitsuba_short_names_16x16.exr", ("color", "normal", "depth")),
])
def test_mitsuba_aov_output(name, fields):
    raw, _ = read_exr(FIX / name)
    got = read_frame(FIX / name)
    assert got.renderer == "Mitsuba 3"
    assert got.frame.present() == fields
    assert np.array_equal(got.frame.color[..., 2], raw["B"])
    depth_channel = got.sources["depth"][0]
    assert depth_channel in ("depth.T", "dd.y.T")
    assert np.array_equal(got.frame.depth[..., 0], raw[depth_channel])


def test_find_fields_names():
    cycles = ["V.Combined.R", "V.Combined.G", "V.Combined.B", "V.Noisy Image.R",
              "V.Noisy Image.G", "V.Noisy Image.B", "V.Denoising Albedo.R",
              "V.Denoising Albedo.G", "V.Denoising Albedo.B"]
    found, layer = find_fields(cycles)
    # when Cycles denoised, Combined is the denoised image: the noisy one is the input
    assert layer == "V" and found["color"] == ("V.Noisy Image.R", "V.Noisy Image.G",
                                                "V.Noisy Image.B")
    found, _ = find_fields(["R", "G", "B", "normal.R", "normal.G", "normal.B", "A"])
    assert found == {"color": ("R", "G", "B"), "normal": ("normal.R", "normal.G", "normal.B")}
    found, _ = find_fields([n for names in CHANNELS.values() for n in names])
    assert found == CHANNELS


def _tracer_like(path, h=6, w=5, **override):
    rng = np.random.default_rng(1)
    ch = {n: rng.random((h, w)).astype(np.float32) for n in ("R", "G", "B", "albedo.R",
                                                              "albedo.G", "albedo.B", "depth.Z",
                                                              "variance.Y")}
    ch.update({"normal.X": np.zeros((h, w), np.float32), "normal.Y": np.zeros((h, w), np.float32),
               "normal.Z": np.ones((h, w), np.float32), "custom.Q": np.full((h, w), 7, np.float16)})
    ch.update(override)
    write_exr(path, ch, {"spp": 4, "scene": "test"})
    return ch


def test_tracer_names_and_separate_guide_files(tmp_path):
    ch = _tracer_like(tmp_path / "t.exr")
    got = read_frame(tmp_path / "t.exr")
    assert got.renderer == "jaxdenoise tracer"
    assert got.frame.present() == ("color", "albedo", "normal", "depth", "variance")
    assert np.array_equal(frame_to_channels(got.frame)["variance.Y"], ch["variance.Y"])
    assert got.channels["custom.Q"].dtype == np.float16
    # oidnDenoise style: plain RGB files holding the albedo and the normal
    alb = np.full((6, 5), 0.25, np.float32)
    write_exr(tmp_path / "alb.exr", {"R": alb, "G": alb, "B": alb})
    write_exr(tmp_path / "nrm.exr", {"R": alb * 0, "G": alb * 0 - 2, "B": alb * 0})
    got = read_frame(tmp_path / "t.exr", albedo=tmp_path / "alb.exr", normal=tmp_path / "nrm.exr")
    assert np.all(got.frame.albedo == 0.25) and np.all(got.frame.normal[..., 1] == -1)
    assert got.sources["albedo"] == ("alb.exr:R", "alb.exr:G", "alb.exr:B")
    write_exr(tmp_path / "small.exr", {"R": alb[:3], "G": alb[:3], "B": alb[:3]})
    with pytest.raises(ReadError, match="albedo file .*small.exr is 5x3 but the colour image is 5x6"):
        read_frame(tmp_path / "t.exr", albedo=tmp_path / "small.exr")


def test_reader_errors(tmp_path):
    with pytest.raises(ReadError, match="no such file"):
        read_frame(tmp_path / "nope.exr")
    write_exr(tmp_path / "y.exr", {"Y": np.ones((2, 2), np.float32)})
    with pytest.raises(ReadError, match="no colour channels .* among Y"):
        read_frame(tmp_path / "y.exr")
    r = np.ones((3, 3), np.float32)
    r[1, 1], r[0, 2] = np.nan, np.inf
    one = np.ones((3, 3), np.float32)
    write_exr(tmp_path / "nan.exr", {"R": r, "G": one, "B": one})
    with pytest.raises(ReadError, match="color has 2 pixel.*NaN or Inf.*--sanitize"):
        read_frame(tmp_path / "nan.exr")
    got = read_frame(tmp_path / "nan.exr", sanitize=True)
    assert np.isfinite(got.frame.color).all() and got.frame.color[1, 1, 0] == 0
    assert any("replaced NaN/Inf with 0 in 2 color pixel" in n for n in got.notes)
    assert np.isnan(got.channels["R"][1, 1])  # the input itself is untouched
    _tracer_like(tmp_path / "neg.exr", **{"variance.Y": -np.ones((6, 5), np.float32)})
    with pytest.raises(ReadError, match="variance has negative values"):
        read_frame(tmp_path / "neg.exr")


def test_pfm_guides_and_colour(tmp_path):
    """PFM (oidnDenoise's format): header, then little-endian floats, bottom row first."""
    h, w = 6, 5
    rng = np.random.default_rng(3)
    top_first = rng.random((h, w, 3)).astype(np.float32)

    def pfm(path, img, kind=b"PF"):
        path.write_bytes(kind + b"\n%d %d\n-1.0\n" % (w, h) + img[::-1].astype("<f4").tobytes())

    pfm(tmp_path / "color.pfm", top_first)
    pfm(tmp_path / "albedo.pfm", top_first * 0.5)
    got = read_frame(tmp_path / "color.pfm", albedo=tmp_path / "albedo.pfm")
    assert np.array_equal(got.frame.color, top_first)
    assert np.allclose(got.frame.albedo, top_first * 0.5)
    assert got.renderer == "plain RGB"
    (tmp_path / "bad.pfm").write_bytes(b"PF\n5 6\n-1.0\n" + b"\0" * 12)
    with pytest.raises(ReadError, match="truncated"):
        read_frame(tmp_path / "bad.pfm")
