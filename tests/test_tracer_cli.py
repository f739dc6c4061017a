"""The tracer's front doors: bad input is refused before tracing, CLI, scenes, sequences."""

import numpy as np
import pytest

import importlib

import tracer
from jaxdenoise.io import read_exr
from tracer.cli import main
from jaxdenoise.frame import frame_from_render


@pytest.fixture
def no_tracing(monkeypatch):
    """Fail the test if any path gets traced."""
    def refuse(*a, **k):
        raise AssertionError("tracing started before the arguments were checked")
    monkeypatch.setattr(importlib.import_module("tracer.workers"), "trace", refuse)


@pytest.mark.parametrize("kwargs, message", [
    (dict(scene="nope"), "unknown scene 'nope'; known scenes: .*cornell"),
    (dict(spp=0), "spp must be between 1"),
    (dict(spp=2.5), "spp must be an integer"),
    (dict(width=0), "width must be >= 1"),
    (dict(height=-3), "height must be >= 1"),
    (dict(max_depth=0), "max_depth must be -1"),
    (dict(rr_depth=0), "rr_depth must be >= 1"),
    (dict(frame=-1), "frame must be >= 0"),
])
def test_render_rejects_bad_arguments_before_tracing(no_tracing, kwargs, message):
    args = dict(scene="cornell", spp=4, width=8, height=8) | kwargs
    with pytest.raises(ValueError, match=message):
        tracer.render(args.pop("scene"), **args)


@pytest.mark.parametrize("argv, message", [
    (["render", "nope", "--out", "{tmp}/a.exr"], "known scenes: cornell"),
    (["render", "cornell", "--spp", "0", "--out", "{tmp}/a.exr"], "spp must be"),
    (["render", "cornell", "--max-depth", "-2", "--out", "{tmp}/a.exr"], "max_depth"),
    (["render", "cornell", "--out", "{tmp}/file.txt/a.exr"], "cannot create output directory"),
    (["render", "cornell", "--out", "{tmp}"], "must end in .exr"),
    (["render", "cornell", "--out", "{tmp}/a.png"], "must end in .exr"),
    (["render", "cornell", "--frames", "0", "--out", "{tmp}/a.exr"], "--frames must be >= 1"),
    (["render", "cornell", "--gi-biased", "--out", "{tmp}/a.exr"],
     "--gi-biased needs --gi restir"),
])
def test_cli_errors_are_clear_and_early(no_tracing, tmp_path, capsys, argv, message):
    (tmp_path / "file.txt").write_text("a file, not a directory")
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    assert message in capsys.readouterr().err


def test_cli_refuses_an_unwritable_directory(no_tracing, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    import os
    if os.access(locked, os.W_OK):  # root ignores permissions
        pytest.skip("running as a user that can write anywhere")
    assert main(["render", "cornell", "--out", str(locked / "a.exr")]) == 2
    assert "not writable" in capsys.readouterr().err


def test_cli_renders_a_sequence_and_lists_scenes(tmp_path, capsys):
    assert main(["scenes"]) == 0
    listed = capsys.readouterr().out
    assert all(name in listed for name in tracer.scenes())
    out = tmp_path / "new" / "dir" / "seq.exr"  # missing directories are created
    assert main(["render", "cornell", "--spp", "2", "--width", "16", "--height", "12",
                 "--frames", "2", "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # --quiet: no progress bar
    ch0, h0 = read_exr(out.parent / "seq_0000.exr")
    ch1, h1 = read_exr(out.parent / "seq_0001.exr")
    assert ch0["R"].shape == (12, 16) and h0["frame"] == 0 and h1["frame"] == 1
    assert np.all(ch0["motion.X"] == 0) and np.any(ch1["motion.X"] != 0)


def test_motion_vectors_point_to_the_same_surface_in_the_previous_frame():
    f0, f1 = (frame_from_render(r) for r in tracer.render_sequence(
        "cornell", frames=2, first=3, spp=1, width=48, height=48))
    h, w = f1.shape
    y, x = np.mgrid[0:h, 0:w]
    px = np.floor(x + 0.5 + f1.motion[..., 0]).astype(int)
    py = np.floor(y + 0.5 + f1.motion[..., 1]).astype(int)
    inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    assert inside.mean() > 0.9 and np.abs(f1.motion).max() > 0.5
    same = f0.objectid[py[inside], px[inside], 0] == f1.objectid[inside][:, 0]
    assert same.mean() > 0.97
    with pytest.raises(ValueError, match="frames must be"):
        tracer.render_sequence("cornell", frames=0, spp=1, width=4, height=4)


def test_cli_renders_restir_gi_in_either_form(tmp_path):
    forms = {}
    for extra in ([], ["--gi-biased"]):
        out = tmp_path / f"gi{len(extra)}.exr"
        assert main(["render", "whiteroom", "--spp", "1", "--width", "12", "--height", "8",
                     "--gi", "restir", "--out", str(out), "--quiet", *extra]) == 0
        channels, header = read_exr(out)
        forms[header["gi_form"]] = channels["R"]
    assert set(forms) == {"unbiased", "biased"}
    assert all(np.all(np.isfinite(r)) for r in forms.values())
