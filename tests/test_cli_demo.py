"""`jaxdenoise demo` in-process at a tiny size with two cheap methods (compiles stay few)."""
import numpy as np
import pytest

from jaxdenoise import registry
from jaxdenoise.cli import main
from jaxdenoise.frame import frame_from_render
from jaxdenoise.io import read_exr


@pytest.fixture(autouse=True)
def _no_disk_cache(monkeypatch):
    """Keep the suite hermetic: main() would otherwise turn on JAX's on-disk compilation cache
    for the whole test process."""
    monkeypatch.setenv("JAXDENOISE_NO_CACHE", "1")


def test_demo_writes_table_exrs_and_png(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--size", "16x12", "--spp", "2", "--ref-spp", "16", "--repeats", "1",
            "--methods", "gaussian,bilateral", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if line.startswith("method"))
    for col in ("relMSE", "MSE", "PSNR", "SSIM", "time ms", "compile ms"):
        assert col in header
    rows = {line.split()[0]: line.split() for line in text.splitlines()
            if line.split() and line.split()[0] in ("noisy", "gaussian", "bilateral")}
    assert set(rows) == {"noisy", "gaussian", "bilateral"}
    for name in ("gaussian", "bilateral"):
        relmse, mse, psnr, ssim, ms, compile_ms = map(float, rows[name][1:])
        assert np.isfinite([relmse, mse, psnr, ssim]).all() and ms > 0 and compile_ms >= 0
        ch, h = read_exr(out / f"{name}.exr")
        assert ch["R"].shape == (12, 16) and h["jaxdenoise.method"] == name
    noisy, h = read_exr(out / "noisy.exr")
    assert h["spp"] == 2 and "albedo.R" in noisy and "variance.Y" in noisy
    refs = list(out.glob("reference/cornell_16x12_16spp_*.exr"))
    assert len(refs) == 1 and read_exr(refs[0])[1]["spp"] == 16
    png = (out / "compare.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run reads the cached reference instead of rendering it again
    assert main(argv + ["-q"]) == 0
    assert capsys.readouterr().out == ""
    assert main(argv[:-2] + ["--out", str(out)]) == 0
    assert "read from" in capsys.readouterr().out


def test_demo_default_method_set_is_every_registered_one(render_small):
    ok, others = registry.available(frame_from_render(render_small(spp=1, size=(8, 8))))
    # the tracer writes every AOV; per-sample output only when asked for
    assert set(ok) | set(others) == set(registry.names())
    assert set(others) == {n for n in registry.names() if "samples" in registry.load(n).needs}


@pytest.mark.parametrize("argv, message", [
    (["--scene", "nowhere"], "unknown scene 'nowhere'; built-in scenes: cornell"),
    (["--methods", "gaussian,nope"], "unknown method 'nope'"),
])
def test_demo_errors(tmp_path, capsys, argv, message):
    assert main(["demo", "--size", "8", "--spp", "1", "--ref-spp", "2", "--out",
                 str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_demo_reports_a_failing_method_and_goes_on(tmp_path, capsys, monkeypatch):
    from jaxdenoise import classical
    from jaxdenoise.denoiser import Denoiser

    class Broken(Denoiser):
        def __call__(self, frame):
            raise RuntimeError("deliberately broken\nsecond line")

    monkeypatch.setitem(classical.NAMED, "broken", Broken)
    assert main(["demo", "--size", "16x12", "--spp", "2", "--ref-spp", "16", "--repeats", "1",
                 "--methods", "broken,gaussian", "--out", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert "broken             FAILED RuntimeError: deliberately broken" in captured.out
    assert "second line" not in captured.out
    assert any(line.startswith("gaussian ") for line in captured.out.splitlines())
    assert (tmp_path / "gaussian.exr").exists() and (tmp_path / "compare.png").exists()
    assert "method(s) broken failed" in captured.err
