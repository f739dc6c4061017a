"""ReSTIR GI's record pass: the paths traced once on the render's pipelines, their final
outputs made from the record (``integrator.with_first_vertex_light``, ``stats_of_paths``)."""

import importlib

import numpy as np

import tracer
from tracer import gi_paths as gp
from tracer import restir_gi as gi
from tracer.integrator import trace, with_first_vertex_light
from tracer.rng import frame_seed
from tracer.scenes import get_scene

SIZE = dict(width=12, height=8)


def test_outputs_from_the_record_are_those_of_a_second_trace():
    """The channels trace(direct0, indirect0) gives, bit for bit, for max_depth 1 and 5."""
    sc = get_scene("whiteroom")
    cam = sc.camera(0)
    n = SIZE["width"] * SIZE["height"]
    pix, smp = np.tile(np.arange(n), 2), np.repeat(np.arange(2), n)
    rng = np.random.default_rng(0)
    direct0 = rng.random((2 * n, 3)).astype(np.float32)
    indirect0 = rng.random((2 * n, 3))
    for depth in (1, 5):
        kw = dict(seed=3, max_depth=depth, rr_depth=5, **SIZE)
        rec = {}
        first = trace(sc, cam, pix, smp, record=rec, **kw)
        again = trace(sc, cam, pix, smp, direct0=direct0, indirect0=indirect0, **kw)
        got = with_first_vertex_light(first.channels, rec["emit0"], rec["front0"], direct0,
                                      indirect0, depth)
        np.testing.assert_array_equal(got, again.channels)
        assert not np.shares_memory(got, first.channels)  # the record is not modified


def test_the_record_pass_keeps_the_path_tracers_own_samples(monkeypatch):
    """A render's recorded paths (on a pool's pipelines) are the path tracer's: the same
    per-path outputs as render(samples=True), and trace_samples' forked record agrees."""
    sc = get_scene("cornell")
    kw = dict(spp=2, seed=5, max_depth=3, **SIZE)
    pt = tracer.render(sc, samples=True, **kw).samples
    seen = {}
    real = gp.first_vertex_gi

    def spy(*a, traced=None, **k):
        seen.setdefault("traced", []).append({name: v.copy() for name, v in traced.items()})
        return real(*a, traced=traced, **k)

    monkeypatch.setattr(importlib.import_module("tracer.render"), "first_vertex_gi", spy)
    with tracer.Pipelines(sc, 2) as pool:
        tracer.render(sc, gi="restir", pool=pool, **kw)
    npix = SIZE["width"] * SIZE["height"]
    per_path = np.concatenate([pt.direct, pt.indirect], axis=-1).reshape(npix, 2, 6)
    for traced in seen["traced"]:
        ch = traced["channels"][0:6].reshape(6, 2, npix).transpose(2, 1, 0)
        np.testing.assert_array_equal(ch, per_path)
    cam = sc.camera(0)
    forked = gp.trace_samples(sc, cam, np.tile(np.arange(npix), 2), np.repeat(np.arange(2), npix),
                              seed=frame_seed(5, 0),
                              width=SIZE["width"], height=SIZE["height"], max_depth=3, rr_depth=5)
    for name in ("channels", "w1", "xs", "prim1", "ok1", "front0"):
        np.testing.assert_array_equal(forked[name], seen["traced"][0][name])


def test_restir_gi_render_keeps_its_samples():
    kw = dict(spp=2, seed=2, max_depth=3, gi="restir", **SIZE)
    state = gi.new_restir_gi(SIZE["width"], SIZE["height"], 2)
    r = tracer.render("whiteroom", samples=True, restir_gi=state, **kw)
    np.testing.assert_allclose(r.samples.indirect.mean(axis=2), r.buffers["indirect"],
                               rtol=1e-6, atol=1e-7)
