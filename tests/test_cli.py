"""`jaxdenoise denoise` in-process on the real Cycles/Mitsuba fixtures, and its error cases.

Compilation dominates the time, so every denoise here is one of a few jitted calls, each
compiled once for the module (``api.run`` compiles once per denoiser structure and frame
shape): "bilateral" on the 32x24 Cycles buffers (colour, albedo, normal, depth) and the default
method of the 16x16 Mitsuba file.
"""
import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jaxdenoise.cli import main
from jaxdenoise.io import read_exr, write_exr

FIX = Path(__file__).parent / "fixtures"


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    """Keep the suite hermetic: main() would otherwise turn on JAX's on-disk compilation cache
    for the whole test process."""
    monkeypatch.setenv("JAXDENOISE_NO_CACHE", "1")
CYCLES = FIX / "cycles_32x24.exr"
MITSUBA = FIX / "mitsuba_short_names_16x16.exr"   # colour, normal, depth; no albedo


def _digest(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _error(capsys, argv, *patterns):
    """Run, expect exit 2 and one stderr line matching every pattern."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("jaxdenoise: error: "), err
    for p in patterns:
        assert p in err[0], (p, err[0])
    return err[0]


@pytest.fixture(scope="module")
def cycles_out(tmp_path_factory):
    """Denoise the Cycles file once with the default method and a preview."""
    d = tmp_path_factory.mktemp("cycles")
    before = _digest(CYCLES)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAXDENOISE_NO_CACHE", "1")
        assert main(["denoise", str(CYCLES), "-o", str(d / "out.exr"), "--method", "bilateral",
                     "--preview", str(d / "out.png"), "-q"]) == 0
    assert _digest(CYCLES) == before            # never modifies its input
    return d


def test_denoise_cycles_keeps_channels_and_header(cycles_out):
    src, src_header = read_exr(CYCLES)
    out, header = read_exr(cycles_out / "out.exr")
    # every input channel is carried through bit-exact; the denoised colour is added as R,G,B
    assert set(out) == set(src) | {"R", "G", "B"}
    for k in src:
        assert np.array_equal(out[k], src[k]), k
    rgb = np.stack([out[c] for c in "RGB"], -1)
    noisy = np.stack([src[f"RenderLayer.Combined.{c}"] for c in "RGB"], -1)
    assert np.isfinite(rgb).all() and not np.allclose(rgb, noisy)
    # Cycles' header survives, with the method and its parameters added
    assert header["cycles.RenderLayer.samples"] == src_header["cycles.RenderLayer.samples"]
    params = json.loads(header["jaxdenoise.params"])
    assert header["jaxdenoise.method"] == "bilateral" and header["jaxdenoise.input"] == CYCLES.name
    assert set(params) == {"sigma_s", "sigma_color"}
    png = (cycles_out / "out.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_denoise_reports_buffers_and_method(tmp_path, capsys):
    assert main(["denoise", str(MITSUBA), "-o", str(tmp_path / "m.exr")]) == 0
    text = capsys.readouterr().out
    assert "Mitsuba 3 EXR, 16x16" in text and "normal" in text and "nn.X/Y/Z" in text
    assert "(no albedo, variance)" in text
    from jaxdenoise import registry
    _, header = read_exr(tmp_path / "m.exr")
    name = header["jaxdenoise.method"]
    assert "albedo" not in registry.load(name).needs   # the best method this file allows
    assert f"method {name}" in text


def test_list_methods(capsys):
    from jaxdenoise import registry
    assert main(["denoise", "--list-methods"]) == 0
    out = capsys.readouterr().out
    assert all(name in out for name in registry.names())
    assert main(["denoise", "--list-methods", str(MITSUBA)]) == 0
    lines = capsys.readouterr().out.splitlines()
    flagged = {line[2:].split()[0]: line[0] for line in lines if line[:1] in "*- "}
    for name in registry.names():
        lacks = set(registry.load(name).needs) - {"color", "normal", "depth", *registry.ESTIMATED}
        assert (flagged[name] == "-") == bool(lacks), name
    assert list(flagged.values()).count("*") == 1


def test_separate_albedo_and_normal_files(cycles_out, tmp_path, capsys):
    src, _ = read_exr(CYCLES)
    alb = {c: np.clip(src[f"RenderLayer.Denoising Albedo.{c}"], 0, 1) for c in "RGB"}
    nrm = {c: src[f"RenderLayer.Denoising Normal.{x}"] for c, x in zip("RGB", "XYZ")}
    colour = {c: src[f"RenderLayer.Combined.{c}"] for c in "RGB"}
    colour["depth.Z"] = src["RenderLayer.Denoising Depth.Z"]
    for name, ch in (("color", colour), ("albedo", alb), ("normal", nrm)):
        write_exr(tmp_path / f"{name}.exr", ch)
    assert main(["denoise", str(tmp_path / "color.exr"), "--albedo", str(tmp_path / "albedo.exr"),
                 "--normal", str(tmp_path / "normal.exr"), "-o", str(tmp_path / "o.exr"),
                 "--method", "bilateral"]) == 0
    out = capsys.readouterr().out
    assert "albedo.exr:R" in out and "normal.exr:R" in out
    # the same result as the multilayer file with its own guides
    a, b = read_exr(tmp_path / "o.exr")[0], read_exr(cycles_out / "out.exr")[0]
    assert all(np.allclose(a[c], b[c], rtol=1e-5, atol=1e-6) for c in "RGB")
    small = {c: v[:8, :8] for c, v in alb.items()}
    write_exr(tmp_path / "small.exr", small)
    _error(capsys, ["denoise", str(tmp_path / "color.exr"), "--albedo", str(tmp_path / "small.exr"),
                    "-o", str(tmp_path / "x.exr")], "albedo file", "is 8x8 but the colour image is 32x24")


def test_params_file_round_trip_and_wrong_filter(tmp_path, capsys):
    from jaxdenoise import registry
    from jaxdenoise.classical import Bilateral
    m = Bilateral()
    params = {k: np.asarray(v) * 2 for k, v in m.parameters().items()}
    registry.save(tmp_path / "bilateral.jdn", m.with_parameters(**params))
    assert main(["denoise", str(CYCLES), "-o", str(tmp_path / "p.exr"), "-q",
                 "--params", str(tmp_path / "bilateral.jdn")]) == 0
    _, header = read_exr(tmp_path / "p.exr")
    assert header["jaxdenoise.method"] == "bilateral"
    saved = json.loads(header["jaxdenoise.params"])
    assert all(np.allclose(saved[k], np.asarray(v)) for k, v in params.items())
    _error(capsys, ["denoise", str(CYCLES), "-o", str(tmp_path / "q.exr"), "--method", "gaussian",
                    "--params", str(tmp_path / "bilateral.jdn")],
           "holds a bilateral denoiser, not gaussian")
    # a per-pixel map fitted on another image size
    maps = {k: np.full((5, 7), float(v)) for k, v in m.parameters().items()}
    registry.save(tmp_path / "maps.jdn", m.with_parameters(**maps))
    _error(capsys, ["denoise", str(CYCLES), "-o", str(tmp_path / "q.exr"),
                    "--params", str(tmp_path / "maps.jdn")], "is 7x5 but the image is 32x24")
    (tmp_path / "junk.jdn").write_text("{not json")
    _error(capsys, ["denoise", str(CYCLES), "-o", str(tmp_path / "q.exr"),
                    "--params", str(tmp_path / "junk.jdn")], "junk.jdn",
           "not a jaxdenoise denoiser file")
    # a 1-D parameter where a scalar or a map belongs: one line, exit status 2
    bad = tmp_path / "bad.jdn"
    registry.save(bad, dataclasses.replace(m, sigma_s=np.ones(3, np.float32)))
    _error(capsys, ["denoise", str(CYCLES), "-o", str(tmp_path / "q.exr"), "--params", str(bad)],
           "'sigma_s'", "scalar or an (H, W) map", "(3,)")


def test_error_missing_and_unreadable_files(tmp_path, capsys):
    _error(capsys, ["denoise", str(tmp_path / "nope.exr"), "-o", str(tmp_path / "o.exr")],
           "nope.exr", "no such file")
    (tmp_path / "junk.exr").write_bytes(b"hello")
    _error(capsys, ["denoise", str(tmp_path / "junk.exr"), "-o", str(tmp_path / "o.exr")],
           "not a readable EXR")
    write_exr(tmp_path / "depth.exr", {"depth.Z": np.ones((4, 4), np.float32)})
    _error(capsys, ["denoise", str(tmp_path / "depth.exr"), "-o", str(tmp_path / "o.exr")],
           "no colour channels", "depth.Z")


def test_error_method_needs_missing_buffer(tmp_path, capsys):
    line = _error(capsys, ["denoise", str(MITSUBA), "-o", str(tmp_path / "o.exr"),
                           "--method", "joint_bilateral"],
                  "'joint_bilateral' needs albedo", "methods that work without it:")
    assert "gaussian" in line.split("without it:")[1]
    _error(capsys, ["denoise", str(MITSUBA), "-o", str(tmp_path / "o.exr"), "--method", "nope"],
           "nope")


def test_error_nan_and_sanitize(tmp_path, capsys):
    src, header = read_exr(MITSUBA)
    src["R"] = src["R"].copy()
    src["R"][3, 4], src["R"][0, 0] = np.nan, np.inf
    write_exr(tmp_path / "nan.exr", src, header)
    _error(capsys, ["denoise", str(tmp_path / "nan.exr"), "-o", str(tmp_path / "o.exr")],
           "color has 2 pixel(s) with NaN or Inf", "--sanitize")
    assert not (tmp_path / "o.exr").exists()
    assert main(["denoise", str(tmp_path / "nan.exr"), "-o", str(tmp_path / "o.exr"),
                 "--sanitize"]) == 0
    assert "replaced NaN/Inf with 0 in 2 color pixel(s)" in capsys.readouterr().out
    out, _ = read_exr(tmp_path / "o.exr")
    assert all(np.isfinite(out[c]).all() for c in "RGB")


@pytest.mark.parametrize("field,channel", [("albedo", "albedo.G"), ("normal", "normal.X"),
                                           ("depth", "depth.T")])
def test_nan_in_a_guide_buffer_is_an_error_naming_it_or_sanitized(tmp_path, capsys, field,
                                                                  channel):
    """NaN/Inf in albedo, normal or depth: the front door (CLI and jaxdenoise.denoise) names the
    buffer; --sanitize replaces them with 0 and counts them, and the output is finite."""
    import jaxdenoise
    from jaxdenoise.readers import ReadError

    src, header = read_exr(FIX / "mitsuba_aov_24x24.exr")
    src[channel] = src[channel].copy()
    src[channel][3, 4], src[channel][5, 6], src[channel][7, 8] = np.nan, np.inf, -np.inf
    write_exr(tmp_path / "nan.exr", src, header)
    _error(capsys, ["denoise", str(tmp_path / "nan.exr"), "-o", str(tmp_path / "o.exr")],
           f"{field} has 3 pixel(s) with NaN or Inf", "--sanitize")
    assert not (tmp_path / "o.exr").exists()
    with pytest.raises(ReadError, match=f"{field} has 3 pixel"):
        jaxdenoise.denoise(str(tmp_path / "nan.exr"))
    assert main(["denoise", str(tmp_path / "nan.exr"), "-o", str(tmp_path / "o.exr"),
                 "--sanitize", "--method", "joint_bilateral"]) == 0
    assert f"replaced NaN/Inf with 0 in 3 {field} pixel(s)" in capsys.readouterr().out
    out, _ = read_exr(tmp_path / "o.exr")
    assert all(np.isfinite(out[c]).all() for c in "RGB")


def test_error_never_overwrites(tmp_path, capsys):
    shutil.copy(MITSUBA, tmp_path / "in.exr")
    before = _digest(tmp_path / "in.exr")
    _error(capsys, ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "in.exr"), "--force"],
           "is the input")
    (tmp_path / "o.exr").write_bytes(b"keep")
    _error(capsys, ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "o.exr")],
           "exists; pass --force")
    assert (tmp_path / "o.exr").read_bytes() == b"keep" and _digest(tmp_path / "in.exr") == before
    assert main(["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "o.exr"), "--force",
                 "-q"]) == 0
    assert read_exr(tmp_path / "o.exr")[0]["R"].shape == (16, 16)
    _error(capsys, ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "no" / "o.exr")],
           "does not exist")


def test_error_preview_must_differ_from_the_output_and_every_input(tmp_path, capsys):
    shutil.copy(MITSUBA, tmp_path / "in.exr")
    shutil.copy(MITSUBA, tmp_path / "albedo.exr")
    before = {n: _digest(tmp_path / n) for n in ("in.exr", "albedo.exr")}
    _error(capsys, ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "o.exr"),
                    "--preview", str(tmp_path / "o.exr")], "must be different files")
    _error(capsys, ["denoise", str(tmp_path / "in.exr"), "-o", str(tmp_path / "o.exr"),
                    "--preview", str(tmp_path / "albedo.exr"), "--albedo",
                    str(tmp_path / "albedo.exr"), "--force"], "is the input", "albedo.exr")
    assert before == {n: _digest(tmp_path / n) for n in before}
    assert not (tmp_path / "o.exr").exists()


def test_carried_header_drops_unwritable_attributes():
    from jaxdenoise.api import carried_header
    keep, dropped = carried_header({"spp": 4, "name": "x", "m": np.eye(4, dtype=np.float32),
                                    "tiles": object(), "chroma": object()})
    assert set(keep) == {"spp", "name", "m"} and dropped == ["tiles", "chroma"]


def test_denoise_tracer_exr(render_small, tmp_path, capsys):
    r = render_small(spp=2, size=(24, 32))
    write_exr(tmp_path / "t.exr", r.channels(), r.header)
    assert main(["denoise", str(tmp_path / "t.exr"), "-o", str(tmp_path / "o.exr"),
                 "--method", "gaussian"]) == 0
    text = capsys.readouterr().out
    assert "jaxdenoise tracer EXR, 32x24" in text and "variance.Y" in text
    out, header = read_exr(tmp_path / "o.exr")
    src = r.channels()
    assert header["spp"] == 2 and header["jaxdenoise.method"] == "gaussian"
    for k in src:
        if k not in "RGB":
            assert np.array_equal(out[k], src[k]), k      # every AOV carried untouched
    assert not np.array_equal(out["G"], src["G"])


def test_console_script_and_exit_status(tmp_path):
    import subprocess
    import sys
    from importlib.metadata import entry_points
    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "jaxdenoise"]
    assert ep.value == "jaxdenoise.cli:main"
    proc = subprocess.run([sys.executable, "-m", "jaxdenoise.cli", "denoise",
                           str(tmp_path / "nope.exr"), "-o", str(tmp_path / "o.exr")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"jaxdenoise: error: {tmp_path / 'nope.exr'}: no such file"]


def test_fit_subcommand_then_denoise_with_its_params(render_small, tmp_path, capsys):
    """`jaxdenoise fit` (jaxdenoise.cli_fit) writes a file that `denoise --params` applies."""
    for name, r in (("n", render_small(spp=2, size=(24, 32))),
                    ("r", render_small(spp=32, seed=9, size=(24, 32)))):
        write_exr(tmp_path / f"{name}.exr", r.channels(), r.header)
    argv = ["fit", "--pair", str(tmp_path / "n.exr"), str(tmp_path / "r.exr"),
            "--method", "gaussian", "--max-steps", "3", "-q", "-o", str(tmp_path / "p.jdn")]
    assert main(argv) == 0
    from jaxdenoise import registry
    fitted, meta = registry.load_file(tmp_path / "p.jdn")
    assert registry.name_of(fitted) == "gaussian" and meta["report"]["method"] == "gaussian"
    assert main(["denoise", str(tmp_path / "n.exr"), "-o", str(tmp_path / "d.exr"), "-q",
                 "--params", str(tmp_path / "p.jdn")]) == 0
    _, header = read_exr(tmp_path / "d.exr")
    assert header["jaxdenoise.method"] == "gaussian"
    used = json.loads(header["jaxdenoise.params"])
    assert used["sigma_s"] == pytest.approx(float(fitted.sigma_s), rel=1e-6)
    # an existing output is kept unless --force
    before = _digest(tmp_path / "p.jdn")
    _error(capsys, argv, "p.jdn exists; pass --force")
    assert _digest(tmp_path / "p.jdn") == before


def test_error_header_declares_more_pixels_than_the_limit(tmp_path, capsys, monkeypatch):
    from jaxdenoise import readers

    read = []
    monkeypatch.setattr(readers, "read_exr", lambda p: read.append(p))  # must not be reached
    _error(capsys, ["denoise", str(CYCLES), "-o", str(tmp_path / "o.exr"), "--max-pixels",
                    "700"], "declares 32x24 pixels", "limit of 700", "--max-pixels")
    assert read == [] and not (tmp_path / "o.exr").exists()
