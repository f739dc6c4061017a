"""The one render cache: a render read back is the render, and the key covers every option,
the scene's content and the tracer's code."""

import numpy as np
import pytest

import tracer
from tracer import cache as C

KW = dict(spp=2, width=8, height=6, seed=1)


def test_a_cached_render_reads_back_bit_for_bit(tmp_path):
    a = tracer.render_cached("cornell", cache_dir=tmp_path, frame=1, jitter=True, **KW)
    b = tracer.render_cached("cornell", cache_dir=tmp_path, frame=1, jitter=True, **KW)
    assert "cached" not in a.stats and b.stats["cached"] and b.stats["seconds"] > 0
    assert list(a.buffers) == list(b.buffers) and a.jitter == b.jitter != (0.0, 0.0)
    for field in a.buffers:
        assert a.buffers[field].dtype == b.buffers[field].dtype
        assert np.array_equal(a.buffers[field], b.buffers[field]), field
    assert b.header["spp"] == 2 and b.header["scene"] == "cornell"
    assert [p.name for p in tmp_path.iterdir()] == [C.cached_path("cornell", tmp_path, frame=1,
                                                                  jitter=True, **KW).name]


def test_the_key_covers_every_option_and_nothing_else(tmp_path):
    base = C.cached_path("cornell", tmp_path, **KW)
    assert C.cached_path("cornell", tmp_path, max_depth=5, lights="power", **KW) == base  # defaults
    assert C.cached_path("cornell", tmp_path, quiet=False, threads=1, **KW) == base
    for change in (dict(spp=3), dict(seed=2), dict(width=9), dict(max_depth=3), dict(rr_depth=2),
                   dict(frame=1), dict(lights="ris"), dict(ris_m=8), dict(jitter=True)):
        assert C.cached_path("cornell", tmp_path, **{**KW, **change}) != base, change
    assert C.cached_path("whiteroom", tmp_path, **KW) != base
    with pytest.raises(TypeError, match="no option"):
        C.cached_path("cornell", tmp_path, colour="red", **KW)
    with pytest.raises(ValueError, match="ReSTIR"):
        C.cached_path("cornell", tmp_path, restir=object(), **KW)


def test_the_key_follows_the_scene_content_and_the_tracer_version(tmp_path, monkeypatch):
    from tracer.procedural import random_scene
    a, b = random_scene(3), random_scene(3)
    assert C.cached_path(a, tmp_path, **KW) == C.cached_path(b, tmp_path, **KW)
    assert C.cached_path(random_scene(4), tmp_path, **KW) != C.cached_path(a, tmp_path, **KW)
    base = C.cached_path("cornell", tmp_path, **KW)
    monkeypatch.setattr(C, "tracer_version", lambda: "another tracer")
    assert C.cached_path("cornell", tmp_path, **KW) != base


def test_no_cache_dir_renders_without_a_file(tmp_path):
    r = tracer.render_cached("cornell", cache_dir=None, **KW)
    assert r.buffers["color"].shape == (6, 8, 3) and not list(tmp_path.iterdir())
