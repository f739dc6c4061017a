"""`jaxdenoise fit` end to end on a tiny render: writes a denoiser file that loads back."""

import json

from jaxdenoise import registry
from jaxdenoise.classical import Bilateral
from jaxdenoise.cli import main


def test_fit_command_writes_params_and_report(tmp_path, capsys):
    out, rep = tmp_path / "p.jdn", tmp_path / "r.json"
    rc = main(["fit", "--scene", "cornell", "--spp", "4", "--seeds", "0", "--held-out-seeds", "2",
               "--ref-spp", "64", "--size", "16", "16", "--method", "bilateral",
               "--max-steps", "5", "-o", str(out), "--report", str(rep)])
    assert rc == 0
    fitted, meta = registry.load_file(out)
    assert isinstance(fitted, Bilateral) and set(fitted.parameters()) == {"sigma_s", "sigma_color"}
    report = json.loads(rep.read_text())
    assert meta["report"]["held_out_loss"] == report["held_out_loss"]
    assert report["held_out_loss"] < report["held_out_initial_loss"]
    assert "bilateral (global, LBFGS)" in capsys.readouterr().out


def test_fit_command_names_bad_input(tmp_path, capsys):
    assert main(["fit", "-o", str(tmp_path / "p.jdn")]) == 2
    assert "either as --pair" in capsys.readouterr().err
    assert main(["fit", "--scene", "nowhere", "-o", str(tmp_path / "p.jdn")]) == 2
    assert "unknown scene" in capsys.readouterr().err


def test_fit_refuses_an_existing_output_without_force(tmp_path, capsys):
    """`fit -o` (and `--report`) never replaces an existing file unless --force; the refusal
    comes before any rendering, and the old file is left as it was."""
    out, rep = tmp_path / "p.jdn", tmp_path / "r.json"
    for existing in (out, rep):
        existing.write_text("old")
        args = ["fit", "--scene", "cornell", "--method", "bilateral", "-o", str(out)]
        assert main(args + ["--report", str(rep)]) == 2
        assert f"output {existing} exists; pass --force" in capsys.readouterr().err
        assert existing.read_text() == "old"
        existing.unlink()
    (tmp_path / "in.exr").write_text("not an exr")
    assert main(["fit", "--pair", str(tmp_path / "in.exr"), str(tmp_path / "in.exr"),
                 "-o", str(tmp_path / "in.exr"), "--force"]) == 2
    assert "jaxdenoise never overwrites its input" in capsys.readouterr().err
