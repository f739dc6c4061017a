"""``jaxdenoise denoise-sequence``: the command's frames against the library's, and its errors."""

from __future__ import annotations

import numpy as np
import pytest

import tracer
from jaxdenoise.cli import main
from jaxdenoise.io import read_exr, write_exr
from jaxdenoise.readers import read_frame
from jaxdenoise.temporal import SVGF, TAA, Chain, filter_sequence


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Three jittered 1-spp frames of cornell's camera path, as the tracer writes them."""
    folder = tmp_path_factory.mktemp("seq")
    paths = []
    for k, r in enumerate(tracer.render_sequence("cornell", frames=3, spp=1, width=16,
                                                 height=12, jitter=True, quiet=True)):
        paths.append(folder / f"f_{k:04d}.exr")
        r.write(paths[-1])
    return paths


def test_writes_what_filter_sequence_gives_and_undoes_the_jitter(frames, tmp_path, capsys):
    out = tmp_path / "d.exr"
    assert main(["denoise-sequence", *map(str, frames), "-o", str(out), "-q"]) == 0
    loaded = [read_frame(p) for p in frames]
    jitter = [np.array([lo.header["jitter_x"], lo.header["jitter_y"]], np.float32)
              for lo in loaded]
    assert all(np.any(j) for j in jitter)  # the frames are jittered, so TAA must be told
    assert all(np.array_equal(lo.frame.jitter, j) for lo, j in zip(loaded, jitter))
    want = filter_sequence(Chain((SVGF(), TAA())),
                           [lo.frame._replace(jitter=j) for lo, j in zip(loaded, jitter)]).color
    for k in range(3):
        channels, header = read_exr(tmp_path / f"d_{k:04d}.exr")
        got = np.stack([channels[c] for c in "RGB"], -1)
        np.testing.assert_allclose(got, want[k], rtol=1e-5, atol=1e-6)
        assert header["jaxdenoise.method"] == "svgf+taa"
        assert header["jaxdenoise.input"] == frames[k].name
        np.testing.assert_array_equal(channels["albedo.R"], loaded[k].channels["albedo.R"])
    assert main(["denoise-sequence", *map(str, frames), "-o", str(out)]) == 2  # no --force
    assert "exists; pass --force" in capsys.readouterr().err


def test_errors_name_the_file_and_the_problem(frames, tmp_path, capsys):
    channels, _ = read_exr(frames[1])
    write_exr(tmp_path / "rgb.exr", {c: channels[c] for c in "RGB"})
    small = {c: channels[c][:8] for c in channels}
    write_exr(tmp_path / "small.exr", small)
    cases = [([frames[0], tmp_path / "rgb.exr"], [], "rgb.exr: method 'svgf+taa' needs albedo"),
             ([frames[0], tmp_path / "small.exr"], [], "small.exr is 8x16 but"),
             ([frames[0]], ["--method", "kpcn"], "'kpcn' is a single-frame method")]
    for inputs, extra, message in cases:
        argv = ["denoise-sequence", *map(str, inputs), "-o", str(tmp_path / "o.exr"), *extra]
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert not list(tmp_path.glob("o_*"))
