"""ReSTIR GI: the reconnection Jacobian, unbiased merging, disocclusion, and the tracer."""

import numpy as np
import pytest

import tracer
from tracer import gi_paths as gp
from tracer import restir_gi as gi
from tracer.reservoir import Reservoirs
from tracer.restir import ShadingPoints
from tracer.scenes import get_scene


def _solid_angle(x, corners):
    """Solid angle at x (3,) of the planar triangle ``corners`` (3, 3) (Van Oosterom and
    Strackee 1983)."""
    a, b, c = (corners - x)
    la, lb, lc = np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(c)
    num = abs(np.dot(a, np.cross(b, c)))
    den = la * lb * lc + np.dot(a, b) * lc + np.dot(a, c) * lb + np.dot(b, c) * la
    return 2 * np.arctan2(num, den)


def test_jacobian_matches_the_ratio_of_finite_solid_angles():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xs = rng.normal(size=3)
        ns = rng.normal(size=3)
        ns /= np.linalg.norm(ns)
        # two first vertices in front of the sample's surface
        x_old, x_new = (xs + ns * rng.uniform(0.5, 2) + rng.normal(size=3) * 0.7 for _ in range(2))
        if np.dot(x_old - xs, ns) <= 0.1 or np.dot(x_new - xs, ns) <= 0.1:
            continue
        t = np.cross(ns, [1.0, 0.0, 0.0])
        t /= np.linalg.norm(t)
        s = np.cross(ns, t)
        h = 1e-3  # a tiny triangle on the sample's surface around xs
        tri = np.stack([xs + h * t, xs + h * s, xs - h * (t + s)])
        fd = _solid_angle(x_new, tri) / _solid_angle(x_old, tri)
        j = gi.reconnection_jacobian(x_new[:, None], x_old[:, None], xs[:, None], ns[:, None])
        np.testing.assert_allclose(j[0], fd, rtol=2e-3)
    # behind the sample's surface: no reconnection
    j = gi.reconnection_jacobian(np.array([[0.0], [0.0], [-1.0]]), np.array([[0.0], [0.0], [1.0]]),
                                 np.zeros((3, 1)), np.array([[0.0], [0.0], [1.0]]))
    assert j[0] == 0


def test_merging_a_reconnected_reservoir_is_unbiased():
    """Two first vertices r and q over a lit square (z = 0, normal +z, radiance g(x, y)): q's
    reservoir (RIS over M uniform area samples, target at q) merged into r's own one-sample
    reservoir with the Jacobian estimates r's integral of f_r = g cos_r cos_s / d^2 over the
    square (1/Z weights), whose value is computed by quadrature."""
    r_pt, q_pt = np.array([0.3, -0.2, 1.0]), np.array([-0.6, 0.5, 0.7])
    g = lambda p: 1.0 + 4.0 * np.exp(-8 * ((p[0] - 0.3) ** 2 + (p[1] + 0.1) ** 2))  # noqa: E731
    nz = np.array([0.0, 0.0, 1.0])

    def integrand(x, p):  # (3, K) sample points, solid-angle integrand at first vertex x
        d = p - x[:, None]
        d2 = (d * d).sum(0)
        cos_x = np.maximum(-d[2], 0) / np.sqrt(d2)  # first vertex looks down (normal -z)
        return g(p) * cos_x

    def solid_pdf(x, p):  # area-uniform sampling of [-1, 1]^2 as a solid-angle pdf at x
        d = x[:, None] - p
        d2 = (d * d).sum(0)
        return d2 / (4.0 * d[2] / np.sqrt(d2))

    u = (np.arange(800) + 0.5) / 800 * 2 - 1
    gx, gy = np.meshgrid(u, u)
    grid = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    exact = np.mean(integrand(r_pt, grid) / solid_pdf(r_pt, grid))

    rng = np.random.default_rng(1)
    n, m = 200_000, 4
    pts_q = rng.uniform(-1, 1, (3, m, n))
    pts_q[2] = 0
    ph_q = integrand(q_pt, pts_q.reshape(3, -1)).reshape(m, n)
    rq = Reservoirs.resample({"xs": pts_q}, ph_q / solid_pdf(q_pt, pts_q.reshape(3, -1)).reshape(m, n),
                             ph_q, np.full(n, m), rng.random(n))
    rq.finalize()
    own = rng.uniform(-1, 1, (3, n))
    own[2] = 0
    ph_r = np.stack([integrand(r_pt, own), integrand(r_pt, rq.sample["xs"])])
    jac = gi.reconnection_jacobian(r_pt[:, None], q_pt[:, None], rq.sample["xs"],
                                   np.broadcast_to(nz[:, None], (3, n)))
    w = np.stack([ph_r[0] / solid_pdf(r_pt, own), ph_r[1] * rq.W * rq.M * jac])
    out = Reservoirs.resample({"xs": np.stack([own, rq.sample["xs"]], axis=1)}, w, ph_r,
                              1 + rq.M, rng.random(n))
    out.finalize()  # every input covers the whole square here: Z = sum M is unbiased
    est = integrand(r_pt, out.sample["xs"]) * out.W
    se = est.std() / np.sqrt(n)
    assert abs(est.mean() - exact) < 4 * se, (est.mean(), exact, se)
    # without the Jacobian the same merge is off by far more than the noise
    w_nojac = np.stack([w[0], ph_r[1] * rq.W * rq.M])
    bad = Reservoirs.resample({"xs": np.stack([own, rq.sample["xs"]], axis=1)}, w_nojac, ph_r,
                              1 + rq.M, np.random.default_rng(2).random(n))
    bad.finalize()
    est_bad = integrand(r_pt, bad.sample["xs"]) * bad.W
    assert abs(est_bad.mean() - exact) > 10 * se


def _plane_points(n, depth=1.0):
    p = np.stack([np.linspace(-1, 1, n), np.zeros(n), np.full(n, -depth)], axis=1)
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    return ShadingPoints(p, up, up, np.full((n, 3), 0.5), np.full(n, depth), np.ones(n, bool))


def _samples(n, rng):
    xs = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, 0.0)]).astype(np.float32)
    ns = np.tile(np.array([[0.0], [0.0], [-1.0]], np.float32), (1, n))
    L = np.full((3, n), 2.0, np.float32)
    return gi.Samples(xs, ns, L, np.full(n, 0.3), np.ones(n, bool), np.ones(n, bool))


def test_disocclusion_resets_the_history():
    rng = np.random.default_rng(3)
    h, w = 1, 8
    st = gi.ReSTIRGI(gi.GIConfig(spatial=False, unbiased=False), (h, w))
    see = lambda p, n, x, nx: np.ones(len(p), bool)  # noqa: E731
    for _ in range(3):
        st.frame(_plane_points(w), _samples(w, rng), see, rng)
    assert np.all(st.prev[0].M == 3)  # static and similar: the history grows
    moved = _plane_points(w, depth=2.0)  # every point now twice as far: disoccluded
    st.frame(moved, _samples(w, rng), see, rng)
    assert np.all(st.prev[0].M == 1)
    motion = np.tile([[100.0, 0.0]], (w, 1))  # reprojected outside the image
    st.frame(moved, _samples(w, rng), see, rng, motion=motion)
    assert np.all(st.prev[0].M == 1)
    st.frame(moved, _samples(w, rng), see, rng)
    assert np.all(st.prev[0].M == 2)


SIZE = dict(width=16, height=12)


def test_without_reuse_restir_gi_is_the_path_tracer():
    """One sample, no reuse: f_r cos L / pdf of the path's own bounce, which differs from the
    path tracer's only by the reconnection starting at the hit point, not at the ray origin
    offset along the normal (percents where the second vertex is millimetres away)."""
    sc = get_scene("cornell")
    st = gi.new_restir_gi(SIZE["width"], SIZE["height"], 4, temporal=False, spatial=False)
    o = gp.first_vertex_gi(sc, 0, spp=4, seed=3, max_depth=5, rr_depth=5, state=st, **SIZE)
    a, b = o["indirect0"], o["pt_indirect"]
    rel = np.abs(a - b).max(axis=-1) / np.maximum(b.max(axis=-1), 1e-6)
    assert np.mean(rel < 1e-2) > 0.98 and abs(a.mean() / b.mean() - 1) < 3e-3


@pytest.mark.parametrize("unbiased", [True, False])
def test_restir_gi_mean_matches_path_tracing(unbiased):
    """Image mean of the last of 3 static frames, 24 chains, against path tracing's of the
    same frames: the unbiased form within 4 standard errors; the biased form's bias printed
    (it darkens where neighbours cannot see a sample or reconnect to it)."""
    sc = get_scene("cornell")
    chains = 24
    st = gi.new_restir_gi(SIZE["width"], SIZE["height"], chains, unbiased=unbiased, radius=4.0)
    pt = []
    for f in range(3):
        o = gp.first_vertex_gi(sc, 0, spp=chains, seed=11 + f, max_depth=5, rr_depth=5,
                               state=st, **SIZE)
        pt.append(o["pt_indirect"].mean(axis=(1, 2)))
    a, b = np.concatenate(pt), o["indirect0"].mean(axis=(1, 2))
    z = (b.mean() - a.mean()) / np.sqrt(b.var() / len(b) + a.var() / len(a))
    print(f"ReSTIR GI unbiased={unbiased}: relative bias {b.mean() / a.mean() - 1:+.4f} (z {z:+.1f})")
    r, pts = st.prev
    assert r.M[pts.valid].mean() > 3  # reuse happened
    if unbiased:
        assert abs(z) < 4


def test_restir_gi_renders_are_bit_identical_for_any_number_of_pipelines():
    kw = dict(spp=2, seed=4, max_depth=4, gi="restir", **SIZE)
    imgs = []
    for threads in (1, 2, 3):
        state = gi.new_restir_gi(SIZE["width"], SIZE["height"], 2)
        for f in range(2):
            r = tracer.render("whiteroom", frame=f, threads=threads, restir_gi=state, **kw)
        imgs.append(r.buffers)
    for fr in imgs[1:]:
        np.testing.assert_array_equal(fr["indirect"], imgs[0]["indirect"])
        np.testing.assert_array_equal(fr["color"], imgs[0]["color"])
    assert r.header["gi"] == "restir"
    # the direct light is the path tracer's, the indirect light is ReSTIR GI's
    pt = tracer.render("whiteroom", frame=1, **{**kw, "gi": "path"})
    np.testing.assert_allclose(pt.buffers["direct"], imgs[0]["direct"], rtol=1e-5, atol=1e-6)
    assert not np.array_equal(pt.buffers["indirect"], imgs[0]["indirect"])


def test_unknown_gi_is_a_clear_error():
    with pytest.raises(ValueError, match="known: path, restir"):
        tracer.render("cornell", spp=1, gi="photons", **SIZE)


def test_cli_renders_a_restir_gi_sequence_with_restir_lights(tmp_path):
    from tracer.cli import main
    from tracer.exr import read_exr

    out = tmp_path / "gi.exr"
    assert main(["render", "manylights-pan", "--spp", "1", "--width", "12", "--height", "8",
                 "--max-depth", "3", "--frames", "2", "--lights", "restir", "--gi", "restir",
                 "--quiet", "--out", str(out)]) == 0
    channels, header = read_exr(tmp_path / "gi_0001.exr")
    assert header["gi"] == "restir" and header["lights"] == "restir"
    assert np.all(np.isfinite(channels["R"]))
