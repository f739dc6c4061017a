"""``jaxdenoise.denoise(path)``, the default method, lowers the error of the Mitsuba 3 and
Blender 5 Cycles fixtures against their references.

Fixtures (``tests/fixtures/make_room_pairs.py``): the ``room`` scene of ``studies.xr_scenes``,
32x32, 4 spp, and an 8192 spp reference of another seed, from each renderer. Measured with the
default method (KPCN) of the shipped models, relMSE noisy -> denoised:

    mitsuba: 0.3886 -> 0.0266 (0.068x)    cycles: 0.5137 -> 0.0205 (0.040x)

(the joint bilateral at its defaults reaches 0.84x and 0.90x, the Gaussian 0.25x and 0.093x).
The bound, at most 0.2x the noisy relMSE, leaves the default 3x (Mitsuba) and 5x (Cycles) of
room, and fails a method that stops filtering or barely filters. The files are read, not
rendered: neither renderer is needed here.
"""

from pathlib import Path

import numpy as np
import pytest

import jaxdenoise
from jaxdenoise import metrics, registry
from jaxdenoise.readers import read_frame

FIXTURES = Path(__file__).parent / "fixtures"
MAX_RATIO = 0.2
PAIRS = {"mitsuba": ("mitsuba_room_32px_4spp.exr", "mitsuba_room_32px_ref8192spp.exr"),
         "cycles": ("cycles5_room_32px_4spp.exr", "cycles5_room_32px_ref8192spp.exr")}


def _frame(path):
    return read_frame(path).frame


@pytest.mark.parametrize("renderer", sorted(PAIRS))
def test_default_method_lowers_the_error_of_renderer_fixtures(renderer):
    noisy_path, ref_path = (FIXTURES / n for n in PAIRS[renderer])
    noisy, ref = _frame(noisy_path), np.asarray(_frame(ref_path).color)
    # the guides are read, so the default is a guided method, not a colour-only fallback
    assert {"albedo", "normal", "depth"} <= set(noisy.present())
    out = jaxdenoise.denoise(str(noisy_path))
    before = float(metrics.relmse(np.asarray(noisy.color), ref))
    after = float(metrics.relmse(out.color, ref))
    assert after <= MAX_RATIO * before, (renderer, registry.choose(noisy)[0], before, after)
