"""``box_walls``: closest hits with a room's walls in numpy against the whole scene's Embree."""

import numpy as np
import pytest

import tracer
from tracer.box_walls import box_walls, camera_side, closest_hits
from tracer.scene import Scene
from tracer.scenes import get_scene
from jaxdenoise.frame import frame_from_render


def test_cornell_box_of_walls():
    sc = get_scene("cornell")
    walls = box_walls(sc.tris, sc.object_id)
    names = [sc.object_names[sc.object_id[t - 1] - 1] if t else None for t in walls.wall1]
    # by face (-x, +x, -y, +y, -z, +z): the floor, not the large box's foot 1 cm below it;
    # the front is open
    assert names == ["red-wall", "green-wall", "floor", "ceiling", "back", None]
    assert np.allclose(walls.lo.ravel(), -1) and np.allclose(walls.hi.ravel(), 1)
    assert camera_side(walls, sc.camera().origin) == "open"
    assert camera_side(walls, (0, 0, 0)) == "inside"
    assert camera_side(walls, (0, 0, -3)) == "wall"
    assert get_scene("thin").walls() is None  # open: two walls only


def _same_hit(sc, ours, o, d, tmax=None):
    """Whether ``ours`` (n,) are the whole scene's closest hits of rays o + t d (3, n): the
    same triangle, the other half of the same object's face, or a coplanar face at the same
    distance (a box's foot on the floor: a tie either may win)."""
    info = sc.embree().run(np.ascontiguousarray(np.broadcast_to(o, d.shape).T),
                           np.ascontiguousarray(d.T), output=1,
                           dists=None if tmax is None else tmax.copy())
    full, t_full = info["primID"], info["tfar"]
    tri = np.maximum(ours, 0)
    n, v0 = sc.normals[tri].T, sc.tris[tri, 0].T
    t_ours = np.einsum("ij,ij->j", n, v0 - o) / np.einsum("ij,ij->j", n, d)
    both = (ours >= 0) & (full >= 0)
    tie = both & (np.abs(t_ours - t_full) <= 1e-4 * (1 + t_full))
    return (ours == full) | (both & (sc.object_id[tri] == sc.object_id[np.maximum(full, 0)])) | tie


@pytest.mark.parametrize("name", ["cornell", "whiteroom", "manylights"])
def test_closest_hits_match_the_whole_scene(name):
    sc = get_scene(name)
    walls, inner = sc.walls()
    full = sc.embree()
    rng = np.random.default_rng(3)
    n = 30000
    lo, hi = walls.lo, walls.hi
    o = (lo + (hi - lo) * rng.random((3, n))).astype(np.float32)  # inside W
    d = (rng.normal(size=(3, n)) * (0.2 + rng.random(n))).astype(np.float32)  # any length
    tmax = np.where(rng.random(n) < 0.1, -1, np.where(rng.random(n) < 0.5, 1e30,
                                                       3 * rng.random(n))).astype(np.float32)
    got, _, _ = closest_hits(walls, inner, full, o, d, tmax)
    assert _same_hit(sc, got, o, d, tmax).all()
    assert (got[tmax < 0] == -1).all()
    # a few origins outside W (under cornell's floor, behind a wall) go to the whole scene
    out = o.copy()
    out[1, :100] = lo[1] - 0.005
    got, _, _ = closest_hits(walls, inner, full, out, d, None)
    assert _same_hit(sc, got, out, d).all()


@pytest.mark.parametrize("origin", [None, (0.0, 0.0, 0.0), (0.3, 0.2, -2.5)])
def test_camera_rays_match_the_whole_scene(origin):
    # cornell's own camera sees W from beyond its open front; then one inside W; one behind
    # the back wall
    sc = get_scene("cornell")
    walls, inner = sc.walls()
    cam = sc.camera() if origin is None else type(sc.camera())(origin, (0.0, -0.2, -1.0))
    rng = np.random.default_rng(4)
    n = 20000
    d = cam.directions(rng.random(n, dtype=np.float32) * 64, rng.random(n, dtype=np.float32) * 64,
                       64, 64)
    o = np.asarray(cam.origin, np.float32)[:, None]
    got, _, _ = closest_hits(walls, inner, sc.embree(), o, d, None)
    assert _same_hit(sc, got, o, d).all()
    assert (got >= 0).mean() > 0.3


@pytest.mark.parametrize("name", ["cornell", "whiteroom"])
def test_renders_are_bit_identical_to_the_whole_scene_queries(name, monkeypatch):
    kw = dict(spp=4, width=32, height=24, seed=2, quiet=True)
    fast = frame_from_render(tracer.render(name, **kw))
    monkeypatch.setattr(Scene, "walls", lambda self: None)
    monkeypatch.setattr(Scene, "occluders", lambda self: self.embree())
    full = frame_from_render(tracer.render(name, **kw))
    for field in ("color", "direct", "indirect", "albedo", "normal", "depth", "variance"):
        assert np.array_equal(getattr(fast, field), getattr(full, field)), field
