"""Tracer correctness: white furnace, sampling pdfs, estimator split, variance, seeds, EXR."""

import numpy as np
import pytest

import tracer
from jaxdenoise.frame import CHANNELS, frame_from_channels, frame_from_render, validate_frame
from jaxdenoise.io import read_exr
from tracer.camera import Camera
from tracer.lights import sample_light
from tracer.materials import bsdf_eval, eval_bsdf, sample_bsdf
from tracer.scene import Material, SceneBuilder, cube, scale
from tracer.scenes import get_scene

RHO, LE = 0.5, 1.0


def furnace(rho=RHO, le=LE):
    """A closed cube whose inside faces all emit ``le`` and reflect ``rho`` (diffuse)."""
    b = SceneBuilder()
    inward = cube(scale(2.0))[:, [0, 2, 1]]
    b.add("box", inward, Material((rho, rho, rho)), emission=(le, le, le))
    cam = Camera((0.3, -0.2, 0.1), (1.0, 0.5, -1.0))
    return b.build("furnace", lambda frame: cam, "white furnace")


@pytest.mark.parametrize("max_depth", [1, 2, 5])
def test_white_furnace_matches_closed_form(max_depth):
    # radiance after D vertices: le * (1 + rho + ... + rho^(D-1)); rr_depth > D: no roulette
    r = tracer.render(furnace(), spp=8, width=24, height=16, max_depth=max_depth, rr_depth=10)
    expect = LE * (1 - RHO ** max_depth) / (1 - RHO)
    f = frame_from_render(r)
    assert np.allclose(f.color.mean(), expect, rtol=3e-3)
    # direct = emission seen + one bounce; indirect = the rest
    assert np.allclose(f.direct.mean(), LE * (1 + RHO * (max_depth > 1)), rtol=3e-3)
    assert np.allclose(f.indirect.mean(), expect - LE * (1 + RHO * (max_depth > 1)), atol=5e-3)


def test_white_furnace_with_russian_roulette_is_unbiased():
    r = tracer.render(furnace(), spp=16, width=16, height=16, max_depth=-1, rr_depth=2)
    assert np.allclose(r.buffers["color"].mean(), LE / (1 - RHO), rtol=1e-2)


def _directions(n, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@pytest.mark.parametrize("alpha", [None, 0.2, 0.5, 0.9])
def test_bsdf_pdf_integrates_to_one_and_matches_its_sampler(alpha):
    n_dirs = 400_000
    col = lambda v: np.tile(np.float32(v)[:, None], (1, n_dirs))  # noqa: E731  (3, n)
    normal, wi, alb = col([0, 0, 1]), col([0.5, 0, 0.866]), col([0.7, 0.7, 0.7])
    a = np.full(n_dirs, alpha or 1.0, np.float32)
    glossy = np.full(n_dirs, alpha is not None)
    rng = np.random.default_rng(1)
    u1, u2 = rng.random((2, n_dirs), dtype=np.float32)
    wo, weight, spdf = sample_bsdf(wi, normal, alb, a, glossy, u1, u2)
    ok = spdf > 0
    # (1) the pdf over uniform directions of the sphere, E[4 pi pdf], integrates to one, less
    # the share of GGX samples that reflect below the horizon (and are rejected)
    _, pdf = eval_bsdf(wi, np.ascontiguousarray(_directions(n_dirs, 0).T), normal, alb, a, glossy)
    assert 4 * np.pi * pdf.mean() == pytest.approx(ok.mean(), rel=0.02)
    if alpha is None:
        assert ok.mean() > 0.999
    # (2) the sampler's density is its stated pdf: E[1 / pdf] = solid angle of its support
    assert np.mean(np.where(ok, 1 / np.where(ok, spdf, 1), 0)) == pytest.approx(2 * np.pi, rel=0.02)
    wo = wo / np.linalg.norm(wo, axis=0)  # diffuse samples are unnormalised directions
    value, epdf = eval_bsdf(wi[:, ok], wo[:, ok], normal[:, ok], alb[:, ok], a[ok], glossy[ok])
    assert np.allclose(epdf, spdf[ok], rtol=1e-3)
    assert np.allclose(value / epdf, weight[:, ok], rtol=2e-3)
    # the row-vector adapter gives the same numbers
    rows, rpdf = bsdf_eval(wi[:, ok].T, wo[:, ok].T, normal[:, ok].T, alb[:, ok].T, a[ok], glossy[ok])
    assert np.allclose(rows, value.T) and np.allclose(rpdf, epdf)


def _triangle_solid_angle(p, a, b, c):
    """Van Oosterom and Strackee (1983): solid angle of triangle abc seen from p."""
    ra, rb, rc = a - p, b - p, c - p
    la, lb, lc = (np.linalg.norm(x) for x in (ra, rb, rc))
    num = abs(np.dot(ra, np.cross(rb, rc)))
    den = la * lb * lc + np.dot(ra, rb) * lc + np.dot(ra, rc) * lb + np.dot(rb, rc) * la
    return 2 * np.arctan2(num, den)


@pytest.mark.parametrize("scene, point", [("cornell", [0.2, -1.0, 0.3]),  # one parallelogram
                                          ("furnace", [0.3, -0.5, 1.1])])  # 12 triangles, 4 pi
def test_light_pdf_matches_the_solid_angle_of_the_light(scene, point):
    lights = (furnace() if scene == "furnace" else get_scene(scene)).lights
    p = np.float64(point)
    omega = sum(_triangle_solid_angle(p, lights.a[i], lights.b[i], lights.c[i])
                for i in range(len(lights.tri)))
    n = 200_000
    rng = np.random.default_rng(2)
    u = rng.random((3, n), dtype=np.float32)
    s = sample_light(lights, np.tile(p.astype(np.float32)[:, None], (1, n)), *u)
    assert np.all(s.pdf > 0)
    assert np.mean(1 / s.pdf) == pytest.approx(omega, rel=0.01)


def test_direct_plus_indirect_is_colour(render_small):
    f = frame_from_render(render_small())
    assert np.array_equal(f.direct + f.indirect, f.color)
    assert f.indirect.sum() > 0 and f.direct.sum() > 0


def test_aovs_are_valid_and_stated(render_small):
    r = render_small()
    f = validate_frame(frame_from_render(r))
    assert f.objectid.dtype == np.uint32 and f.objectid.max() == len(get_scene("cornell").object_names)
    assert 0 < f.depth.min() and f.depth.max() <= r.header["miss_depth"]
    assert np.all(f.albedo >= 0) and np.all(f.albedo <= 1)
    inside = f.depth[..., 0] < 100  # every sample of the pixel hit the (all diffuse) box
    assert np.all(f.roughness[inside] == 1.0) and np.all(f.roughness[~inside] < 1.0)
    assert np.all(f.motion == 0)  # a single frame has no previous one


def test_variance_of_the_mean_falls_as_one_over_spp():
    # the furnace's radiance is bounded, so the image mean of the estimates is a stable statistic
    v = {spp: tracer.render(furnace(), spp=spp, width=32, height=32, seed=5).buffers["variance"]
         for spp in (4, 16)}
    assert v[4].mean() / v[16].mean() == pytest.approx(4.0, rel=0.1)


def test_variance_estimate_matches_the_spread_across_seeds():
    sc = furnace()
    renders = [tracer.render(sc, spp=4, width=16, height=16, seed=s) for s in range(12)]
    lum = np.stack([r.buffers["color"] @ np.float32([0.2126, 0.7152, 0.0722]) for r in renders])
    empirical = lum.var(axis=0, ddof=1).mean()
    estimated = np.mean([r.buffers["variance"].mean() for r in renders])
    assert estimated == pytest.approx(empirical, rel=0.1)


def test_reproducible_for_a_seed_and_independent_across_seeds_and_pixels(render_small):
    a, b = render_small(seed=0), tracer.render("cornell", spp=4, width=32, height=32, seed=0)
    for field in a.buffers:
        assert np.array_equal(a.buffers[field], b.buffers[field]), field
    one = tracer.render("cornell", spp=4, width=32, height=32, seed=0, threads=1)
    assert np.allclose(one.buffers["color"], a.buffers["color"], rtol=1e-5, atol=1e-6)
    assert not np.array_equal(a.buffers["color"], render_small(seed=1).buffers["color"])
    # in the furnace the exact mean is known: residuals of two seeds, and of neighbouring
    # pixels, must be uncorrelated (|corr| within ~4 standard errors of 0)
    sc, expect = furnace(), LE * (1 - RHO ** 5) / (1 - RHO)
    ra, rc = (tracer.render(sc, spp=2, width=48, height=48, seed=s).buffers["color"][..., 0]
              - expect for s in (3, 4))
    limit = 4 / np.sqrt(ra.size)
    assert abs(np.corrcoef(ra.ravel(), rc.ravel())[0, 1]) < limit
    assert abs(np.corrcoef(ra[:, 1:].ravel(), ra[:, :-1].ravel())[0, 1]) < limit
    assert abs(np.corrcoef(ra[1:].ravel(), ra[:-1].ravel())[0, 1]) < limit


def test_exr_has_every_channel_and_header_attribute(render_small, tmp_path):
    r = render_small()
    r.write(tmp_path / "c.exr")
    channels, header = read_exr(tmp_path / "c.exr")
    assert set(channels) == {n for names in CHANNELS.values() for n in names}
    assert channels["objectid.ID"].dtype == np.uint32
    for key in ("spp", "seed", "scene", "camera_origin", "camera_target", "fov", "miss_depth",
                "miss_albedo", "emitter_albedo", "max_depth", "rr_depth"):
        assert key in header, key
    assert header["spp"] == 4 and header["scene"] == "cornell"
    f = frame_from_channels(channels)
    assert np.array_equal(f.color, r.buffers["color"])
    assert np.array_equal(f.objectid, r.buffers["objectid"])


def test_frames_of_a_sequence_have_independent_noise():
    """The RNG keys include the frame: two frames of one seed are not the same noise."""
    a, b = (tracer.render("cornell", spp=2, seed=3, width=16, height=16, frame=f).buffers["color"]
            for f in (1, 2))
    c = tracer.render("cornell", spp=2, seed=3, width=16, height=16, frame=1).buffers["color"]
    assert np.array_equal(a, c)
    # the camera moves little between frames, so identical keys would give near-identical noise
    assert np.mean(np.abs(a - b)) > 0.2 * np.mean(np.abs(a))


def test_block_keys_equal_the_keys_of_each_path_and_uniforms_are_in_range():
    from tracer.rng import path_keys, uniform2

    pix, smp = np.arange(100, 140), np.arange(3, 9)
    tiled = path_keys(7, np.tile(pix, len(smp)), np.repeat(smp, len(pix)))
    assert np.array_equal(path_keys(7, pix[None, :], smp[:, None]).ravel(), tiled)
    u, v = uniform2(tiled, 4)
    assert u.dtype == np.float32 and 0 <= u.min() and max(u.max(), v.max()) < 1
    assert np.all((u * 2 ** 23) % 1 == 0)  # 23 mantissa bits: a 2^-23 grid
