"""``lights.hit_emitters`` (the last vertex's emitter test) against Embree's closest hits, and
the render it feeds against the closest-hit path."""

import numpy as np
import pytest

import tracer
from tracer import integrator
from tracer.lights import hit_emitters
from tracer.scenes import get_scene
from jaxdenoise.frame import frame_from_render


@pytest.mark.parametrize("name", ["cornell", "whiteroom"])  # parallelograms; 65 emitters
def test_hit_emitters_finds_every_emitter_that_embree_hits_first(name):
    sc = get_scene(name)
    rng = np.random.default_rng(0)
    n = 20000
    lo, hi = sc.tris.reshape(-1, 3).min(0), sc.tris.reshape(-1, 3).max(0)
    o = np.ascontiguousarray((lo + (hi - lo) * rng.random((n, 3))).T, np.float32)
    d = (rng.normal(size=(3, n)) * (0.1 + rng.random(n))).astype(np.float32)  # any length
    tri, t = hit_emitters(sc.lights, o, d)
    hit = sc.embree().run(np.ascontiguousarray(o.T), np.ascontiguousarray(d.T), output=1)
    prim = hit["primID"]
    first = (prim >= 0) & (sc.table[8][np.maximum(prim, 0)] > 0)  # Embree's first hit emits
    assert first.sum() > 100
    owner = np.full(len(sc.tris), -1)
    owner[sc.lights.tri] = sc.lights.owner
    assert np.array_equal(owner[tri[first]], owner[prim[first]])  # the same emitter
    assert np.allclose(t[first], hit["tfar"][first], rtol=1e-5)
    # where ours finds an emitter Embree does not, something else is in front of it
    extra = (tri >= 0) & ~first
    assert np.all(hit["tfar"][extra] < t[extra] * (1 + 1e-5))
    assert np.all(np.isinf(t[tri < 0]))


def test_last_vertex_emitter_test_matches_the_closest_hit_render(monkeypatch):
    kw = dict(spp=8, width=32, height=32, seed=2, max_depth=3)
    fast = frame_from_render(tracer.render("cornell", **kw))
    monkeypatch.setattr(integrator, "FEW_EMITTERS", 0)  # closest hits at every vertex
    full = frame_from_render(tracer.render("cornell", **kw))
    assert np.allclose(fast.color, full.color, rtol=1e-5, atol=1e-6)
    assert np.allclose(fast.variance, full.variance, rtol=1e-4, atol=1e-9)
