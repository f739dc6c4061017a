"""The many-light strategies inside the tracer: render(lights=...), the CLI and the scene."""

import numpy as np
import pytest

import tracer
from jaxdenoise.io import read_exr
from tracer import many_lights as ml
from tracer.light_select import luminance
from tracer.scenes import get_scene

SIZE = dict(width=16, height=12)


def _direct(lights, spp, seed=0, frame=0, **kw):
    r = tracer.render("manylights", spp=spp, seed=seed, frame=frame, max_depth=2,
                      lights=lights, **SIZE, **kw)
    return r


def test_scene_has_over_a_thousand_lights_of_varied_power_and_a_moving_version():
    sc = get_scene("manylights")
    lights = ml.light_set(sc)
    assert len(lights) >= 1000
    assert lights.power.max() / lights.power.min() > 50
    pan = get_scene("manylights-pan")
    assert pan.camera(0) == sc.camera(0) == sc.camera(5)
    assert pan.camera(5).origin != pan.camera(0).origin


@pytest.fixture(scope="module")
def mask():
    return ml.emitter_free_mask(get_scene("manylights"), 0, **SIZE)


def _mean_var(r, mask):
    """Mean luminance over lamp-free pixels and its variance (independent pixels)."""
    return (luminance(r.buffers["color"])[mask].mean(),
            r.buffers["variance"][..., 0][mask].sum() / mask.sum() ** 2)


@pytest.fixture(scope="module")
def power_direct(mask):
    return _mean_var(_direct("power", 256, seed=9), mask)


@pytest.mark.parametrize("lights", ["uniform", "ris"])
def test_nee_strategies_agree_with_power_in_the_image_mean(lights, power_direct, mask):
    ref, var_ref = power_direct
    m, var = _mean_var(_direct(lights, 64, seed=3), mask)
    assert abs(m - ref) < 4 * np.sqrt(var + var_ref), (m, ref)


def test_restir_in_the_renderer_matches_power_without_double_counting(power_direct, mask):
    """Unbiased ReSTIR over 3 frames, 64 chains: the lamp-free image mean within 15% of power
    NEE (its spread over seeds is ~4% here; a double-counted or dropped first-vertex term
    would be off by 50% or more)."""
    ref, _ = power_direct
    state = ml.new_restir(SIZE["width"], SIZE["height"], 64, unbiased=True, radius=4.0)
    for f in range(3):
        r = _direct("restir", 64, seed=5 + f, frame=f, restir=state)
    assert r.header["lights"] == "restir"
    assert abs(luminance(r.buffers["color"])[mask].mean() / ref - 1) < 0.15


def test_restir_replaces_only_the_first_vertex_direct_light():
    kw = dict(spp=2, seed=1, max_depth=4, **SIZE)
    a = tracer.render("manylights", lights="power", **kw)
    b = tracer.render("manylights", lights="restir", **kw)
    np.testing.assert_array_equal(a.buffers["indirect"], b.buffers["indirect"])  # same paths
    assert not np.array_equal(a.buffers["direct"], b.buffers["direct"])


def test_unknown_light_strategy_is_a_clear_error():
    with pytest.raises(ValueError, match="known: uniform, power, ris, restir"):
        _direct("stratified", 1)


def test_cli_renders_a_restir_sequence(tmp_path):
    from tracer.cli import main

    out = tmp_path / "seq.exr"
    assert main(["render", "manylights-pan", "--spp", "1", "--width", "12", "--height", "8",
                 "--max-depth", "2", "--frames", "2", "--lights", "restir", "--quiet",
                 "--out", str(out)]) == 0
    channels, header = read_exr(tmp_path / "seq_0001.exr")
    assert header["lights"] == "restir" and np.all(np.isfinite(channels["R"]))
