"""Smoke test of studies.restir_gi on a tiny size (the full run is the study itself)."""

import pytest

from studies import restir_gi as S


@pytest.mark.slow
def test_quick_study_writes_its_report(tmp_path):
    assert S.main(["--quick", "--no-denoise", "--scenes", "bounce", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "restir_gi.md").read_text()
    assert "ReSTIR GI unbiased" in md and "relative bias" in md
    assert (tmp_path / "restir_gi_mse.png").stat().st_size > 0


def test_scan_names_and_times_a_configuration():
    """One configuration of the equal-time scan on a tiny image: interleaved times, MSEs."""
    import argparse

    import tracer
    from tracer.scenes import get_scene

    st = S.Study(argparse.Namespace(width=12, height=8, frames=3, ref_spp=4, max_depth=3))
    sc = get_scene("whiteroom")
    with tracer.Pipelines(sc, 2) as pool:
        md = S.scan(st, sc, [1], [{"m_clamp": 3.0, "k": 2, "radius": 4.0, "unbiased": False}],
                    pool)
    row = next(line for line in md if line.startswith("| M=3 k=2 r=4 n=1 biased |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[1]) > 0 and float(cells[2]) > 0 and float(cells[3]) >= 0
    assert S.scan_name({"temporal": False}).startswith("no temporal")
