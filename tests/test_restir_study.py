"""Smoke tests of studies.many_lights on tiny sizes (the full run is the study itself)."""

import numpy as np
import pytest

from studies import many_lights as S


def test_effective_counts_grow_with_reuse_when_the_target_is_shared():
    st = S.Study(24, 16, 2, 1, 16, 3.0)
    rows = S.effective_counts(st, seeds=1, m_ref=256, same_point=True)
    names = [r[0] for r in rows]
    meff = dict(zip(names, [r[4] for r in rows]))
    median_m = dict(zip(names, [r[3] for r in rows]))
    assert all(np.isfinite(v) and v > 0 for v in meff.values())
    assert median_m["spatial k=5 n=2 radius 3 px"] > median_m["spatial k=5 n=1 radius 3 px"] > 32
    assert meff["spatial k=5 n=1 radius 3 px"] > 2 * meff["RIS M=32"]


@pytest.mark.slow
def test_quick_study_writes_its_report(tmp_path):
    assert S.main(["--quick", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "many_lights.md").read_text()
    assert "ReSTIR unbiased both" in md and "measured M_eff" in md
    for name in ("manylights", "manylights-pan", "denoised_manylights"):
        assert (tmp_path / f"many_lights_{name}.png").stat().st_size > 0
