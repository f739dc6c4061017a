"""Against Mitsuba 3 (scalar_rgb): converged cornell images agree (skips without mitsuba)."""

import numpy as np
import pytest

import tracer

pytest.importorskip("mitsuba")
from tracer.mitsuba_ref import mitsuba_cornell  # noqa: E402

SPP = 512


def relmse(x, ref):
    return float(np.mean((x - ref) ** 2 / (ref ** 2 + 0.01)))


@pytest.mark.peers
@pytest.mark.parametrize("max_depth, width, height", [(2, 32, 32), (5, 40, 24)])
def test_cornell_agrees_with_mitsuba(max_depth, width, height):
    # a non-square image also checks the field of view on the smaller axis and orientation
    kw = dict(width=width, height=height, spp=SPP, max_depth=max_depth, rr_depth=5)
    ours = tracer.render("cornell", seed=1, **kw).buffers["color"]
    ref, _ = mitsuba_cornell(seed=2, **kw)
    ref2, _ = mitsuba_cornell(seed=3, **kw)
    noise_floor = relmse(ref2, ref)  # two Mitsuba renders at this spp
    # stated bound: within 1.5x Mitsuba's own seed-to-seed relMSE, and below 3e-3 at 512 spp
    assert relmse(ours, ref) < 1.5 * noise_floor
    assert relmse(ours, ref) < 3e-3
    # image means agree per channel (two Mitsuba seeds differ by ~0.5% here: light-edge pixels)
    assert np.allclose(ours.mean(axis=(0, 1)), ref.mean(axis=(0, 1)), rtol=1.5e-2)
