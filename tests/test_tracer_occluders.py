"""``scene.enclosure`` and the shadow-ray scene without it (``Scene.occluders``)."""

import numpy as np
import pytest

from tracer.integrator import EPS
from tracer.scene import enclosure
from tracer.scenes import get_scene


def test_enclosure_is_the_walls_that_bound_the_scene():
    sc = get_scene("cornell")
    names = {sc.object_names[i - 1] for i in sc.object_id[enclosure(sc.tris, sc.normals)]}
    # not the floor: the large box reaches 1 cm below it; not the boxes or the light
    assert names == {"back", "ceiling", "green-wall", "red-wall"}


@pytest.mark.parametrize("name", ["cornell", "whiteroom", "thin"])
def test_shadow_rays_see_the_same_occluders_without_the_enclosure(name):
    sc = get_scene(name)
    assert sc.occluders() is not sc.embree()  # every built-in scene has walls or a floor
    rng = np.random.default_rng(1)
    n = 40000
    # points on random scene triangles, lifted along the normal as the integrator lifts them,
    # towards points on random emitter triangles
    tri = rng.integers(0, len(sc.tris), n)
    u, v = rng.random((2, n))
    u, v = np.where(u + v > 1, 1 - u, u), np.where(u + v > 1, 1 - v, v)
    t = sc.tris[tri].astype(np.float64)
    p = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    o = (p + EPS * sc.normals[tri]).astype(np.float32)
    k = rng.integers(0, len(sc.lights.tri), n)
    u, v = rng.random((2, n))
    u, v = np.where(u + v > 1, 1 - u, u), np.where(u + v > 1, 1 - v, v)
    a, b, c = sc.lights.a[k], sc.lights.b[k], sc.lights.c[k]
    q = a + u[:, None] * (b - a) + v[:, None] * (c - a)
    d = (q - o).astype(np.float32)
    dists = np.full(n, 1 - 1e-3, np.float32)
    full = sc.embree().run(o, d, query="OCCLUDED", dists=dists) >= 0
    ours = sc.occluders().run(o, d, query="OCCLUDED", dists=dists) >= 0
    assert 0.02 < full.mean() < 0.98  # both outcomes occur
    # equal, but for points lifted behind a wall's or floor's plane (a picket's bottom face on
    # the floor, a point at a wall's edge), which the whole scene reports blocked by that wall
    # within the lift's distance of the origin
    differ = np.flatnonzero(full != ours)
    assert len(differ) <= 2e-3 * n
    assert not ours[differ].any()
    hit = sc.embree().run(o[differ], d[differ], output=1)
    assert np.all(enclosure(sc.tris, sc.normals)[hit["primID"]])
    assert np.all(hit["tfar"] * np.linalg.norm(d[differ], axis=1) < 2 * EPS)
