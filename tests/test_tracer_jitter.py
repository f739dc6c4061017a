"""Camera sub-pixel jitter for temporal anti-aliasing: sequence, image shift, header, motion."""

import numpy as np
import pytest

import tracer
from jaxdenoise.io import read_exr
from tracer.camera import Camera, halton_jitter
from tracer.cli import main
from tracer.scene import Material, SceneBuilder, rectangle, scale, translate

NEAR, FAR = 4.0, 8.0  # camera-space depth of the occluder and of the back wall
CAM = Camera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), fov=60.0)


def edge_scene():
    """A wall at depth FAR and, in front of it at depth NEAR, a quad whose right edge is the
    line x = 0.3 and whose top edge is y = -0.2 (world units); static camera."""
    b = SceneBuilder()
    b.add("wall", rectangle(translate(0, 0, -FAR) @ scale(20)), Material((0.5, 0.5, 0.5)))
    b.add("occluder", rectangle(translate(-4.7, -5.2, -NEAR) @ scale(5)), Material((0.5, 0.5, 0.5)))
    b.add("lamp", rectangle(translate(0, 0, -1) @ scale(0.01)), Material((0, 0, 0)),
          emission=(1, 1, 1))
    return b.build("edges", lambda frame: CAM, "a vertical and a horizontal depth edge")


def edge_position(depth):
    """Sub-pixel (x, y) of the occluder's right and top edges from the depth AOV (H, W):
    the occluded length of rows below, and of columns left of, the corner."""
    cover = (FAR - depth) / (FAR - NEAR)  # fraction of each pixel's samples on the occluder
    h, w = depth.shape
    x_edge = cover[h // 2 + 4:, :].sum(axis=1).mean()  # rows well inside the occluder
    y_edge = h - cover[:, : w // 2 - 4].sum(axis=0).mean()
    return x_edge, y_edge


def test_halton_jitter_is_the_centred_halton_2_3_sequence():
    assert halton_jitter(0) == pytest.approx((0.0, 1 / 3 - 0.5))
    assert halton_jitter(1) == pytest.approx((-0.25, 2 / 3 - 0.5))
    assert halton_jitter(2) == pytest.approx((0.25, 1 / 9 - 0.5))
    j = np.array([halton_jitter(k) for k in range(64)])
    assert np.all(j >= -0.5) and np.all(j < 0.5) and np.allclose(j.mean(axis=0), 0, atol=0.02)


@pytest.fixture(scope="module")
def edge_renders():
    sc = edge_scene()
    kw = dict(spp=256, width=32, height=32, max_depth=1, frame=2, seed=1)
    return sc, tracer.render(sc, **kw), tracer.render(sc, jitter=True, **kw)


def test_jitter_shifts_the_image_by_the_stated_sub_pixel_amount(edge_renders):
    sc, plain, jit = edge_renders
    jx, jy = jit.jitter
    assert (jx, jy) == pytest.approx(halton_jitter(2)) and plain.jitter == (0.0, 0.0)
    # where the un-jittered camera sees the edges: project the corner (0.3, -0.2, -NEAR)
    ex, ey = CAM.project(np.array([[0.3, -0.2, -NEAR]]), 32, 32)[0]
    # 256 samples per pixel, averaged over 12+ rows: the edge is located to ~0.01 pixel
    plain_edge, jit_edge = (edge_position(r.buffers["depth"][..., 0]) for r in (plain, jit))
    assert plain_edge == pytest.approx((ex, ey), abs=0.03)
    assert jit_edge == pytest.approx((ex - jx, ey - jy), abs=0.03)
    # the project / rays pair stays consistent under jitter
    jcam = sc.camera(2, jitter=True)
    o, d = jcam.rays(np.array([5.25]), np.array([7.75]), 32, 32)
    assert jcam.project((o + 6.0 * d).astype(np.float64), 32, 32)[0] == pytest.approx((5.25, 7.75), abs=1e-4)


def test_motion_vectors_stay_unjittered(edge_renders):
    _, _, jit = edge_renders
    # static camera: zero to float32 round-off (jittered cameras would give ~0.5 pixel)
    assert np.abs(jit.buffers["motion"]).max() < 1e-4
    kw = dict(spp=1, width=16, height=12, frame=3, seed=0)
    a, b = tracer.render("cornell", **kw), tracer.render("cornell", jitter=True, **kw)
    assert np.abs(a.buffers["motion"]).max() > 0.05
    assert np.array_equal(a.buffers["motion"], b.buffers["motion"])
    assert not np.array_equal(a.buffers["color"], b.buffers["color"])


def test_off_is_the_default_and_the_header_carries_the_jitter(render_small, tmp_path):
    base = render_small()
    off = tracer.render("cornell", spp=4, width=32, height=32, seed=0, jitter=False)
    for field in base.buffers:
        assert np.array_equal(base.buffers[field], off.buffers[field]), field
    assert base.header["jitter_x"] == 0.0 and base.header["jitter_y"] == 0.0
    assert base.header["jitter"] == "none"
    seq = tracer.render_sequence("cornell", frames=2, first=1, spp=1, width=8, height=8,
                                 jitter=True)
    assert [r.jitter for r in seq] == [pytest.approx(halton_jitter(k)) for k in (1, 2)]
    assert main(["render", "cornell", "--spp", "1", "--width", "8", "--height", "8",
                 "--frames", "2", "--jitter", "-q", "-o", str(tmp_path / "j.exr")]) == 0
    for k in (0, 1):
        _, header = read_exr(tmp_path / f"j_{k:04d}.exr")
        assert (header["jitter_x"], header["jitter_y"]) == pytest.approx(halton_jitter(k))
    with pytest.raises(ValueError, match="jitter"):
        tracer.render("cornell", spp=1, width=8, height=8, jitter=0.5)


def test_many_light_strategies_follow_the_jitter():
    """ris estimates the first vertex in a separate G-buffer pass: with jitter it must see the
    same first hits as the integrator, so no light leaks from the occluder's edge."""
    sc = edge_scene()
    kw = dict(spp=16, width=16, height=16, max_depth=2, frame=2, seed=1, jitter=True)
    a = tracer.render(sc, lights="power", **kw).buffers["color"]
    b = tracer.render(sc, lights="ris", **kw).buffers["color"]
    assert np.all(np.isfinite(b)) and b.mean() == pytest.approx(a.mean(), rel=0.1)
