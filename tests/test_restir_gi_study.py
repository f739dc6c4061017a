"""Smoke test of studies.restir_gi on a tiny size (the full run is the study itself)."""

import pytest

from studies import restir_gi as S


@pytest.mark.slow
def test_quick_study_writes_its_report(tmp_path):
    assert S.main(["--quick", "--no-denoise", "--scenes", "bounce", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "restir_gi.md").read_text()
    assert "ReSTIR GI unbiased" in md and "relative bias" in md
    assert (tmp_path / "restir_gi_mse.png").stat().st_size > 0
