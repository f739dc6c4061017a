"""The cross-renderer study: its scenes, file layout and ratio table (no renderer needed), and
a slow smoke test that renders and scores the quick set when Mitsuba and bpy are installed."""
import importlib.util
import math

import numpy as np
import pytest

from studies import cross_renderer as xr
from studies import xr_scenes


def test_scenes_are_closed_meshes_with_known_materials():
    kinds = set()
    for sc in xr_scenes.SCENES.values():
        for m in sc.meshes:
            assert m.positions.shape[1] == 3 and m.faces.max() < len(m.positions)
            assert np.allclose(np.linalg.norm(m.normals, axis=1), 1)
            assert m.uvs.shape == (len(m.positions), 2)
            kinds.add(m.material["type"])
    assert kinds == {"diffuse", "glass", "metal", "light"}
    assert any(sc.env for sc in xr_scenes.SCENES.values())
    with pytest.raises(KeyError, match="known: room"):
        xr_scenes.scene("cornell")


def test_sphere_normals_point_outward_and_faces_agree():
    s = xr_scenes.sphere("s", (1, 2, 3), 0.5, xr_scenes.glass())
    assert np.allclose(s.positions - (1, 2, 3), 0.5 * s.normals)
    a, b, c = (s.positions[s.faces[:, k]] for k in range(3))
    face_n = np.cross(b - a, c - a)
    centre = (a + b + c) / 3 - (1, 2, 3)
    assert np.all(np.sum(face_n * centre, 1) > 0)  # counter-clockwise seen from outside
    # closed: every edge is shared by exactly two triangles (no holes at the poles)
    edges = np.sort(np.concatenate([s.faces[:, [0, 1]], s.faces[:, [1, 2]], s.faces[:, [2, 0]]]),
                    axis=1)
    key = np.round(s.positions[edges].reshape(len(edges), -1), 9)
    _, counts = np.unique(key, axis=0, return_counts=True)
    assert np.all(counts == 2)


def test_render_jobs_cover_every_file_once(tmp_path):
    jobs = xr.render_jobs(tmp_path, ["room", "thin"], 32, [1, 4], 64)
    paths = [j[2] for j in jobs]
    assert len(paths) == len(set(paths)) == 2 * 2 * (2 + 2)
    refs = [j for j in jobs if j[5]]
    assert {j[3] for j in refs} == {32} and {j[4] for j in refs} == set(xr.REF_SEEDS)


def test_render_jobs_name_every_noisy_seed_apart(tmp_path):
    jobs = xr.render_jobs(tmp_path, ["room"], 32, [4], 64, renderers=["mitsuba"], seeds=3)
    noisy = [j for j in jobs if not j[5]]
    assert [j[4] for j in noisy] == [0, 1, 2]
    # seed 0 keeps the name kpcn.data.folder_pairs reads; the others do not match it
    assert [j[2].name for j in noisy] == ["room_32px_4spp.exr", "room_32px_4spp_s1.exr",
                                          "room_32px_4spp_s2.exr"]


def _row(method, relmse, who="ours", seed=0):
    return {"renderer": "mitsuba", "scene": "room", "spp": 4, "seed": seed, "who": who,
            "method": method, "relmse": relmse, "ref_floor": 0.01}


def test_ratio_rows_pick_default_best_and_classical():
    rows = [_row("noisy", 1.0, "-"), _row("kpcn (default)", 0.06), _row("mlp", 0.04),
            _row("atrous", 0.05), _row("gaussian", 0.09), _row("oidn_aux", 0.03, "oidn"),
            _row("mlp (estimated variance)", 0.001, "est_var")]
    (r,) = xr.ratio_rows(rows)
    assert (r["default"], r["best"], r["best_classical"]) == ("kpcn", "mlp", "atrous")
    assert r["default/oidn_aux"] == pytest.approx(2.0)
    assert r["default/best_classical"] == pytest.approx(1.2)
    assert r["default/oidn_aux (-floor)"] == pytest.approx(2.5)
    rows[5]["relmse"] = 0.005  # OIDN below the reference floor: no floor-corrected ratio
    assert math.isnan(xr.ratio_rows(rows)[0]["best/oidn_aux (-floor)"])


def test_ratio_rows_average_the_seeds_and_give_the_range_of_one_seed():
    rows = []
    for seed, (kpcn, jbf, oidn) in enumerate([(0.06, 0.05, 0.03), (0.02, 0.05, 0.02)]):
        rows += [_row("kpcn (default)", kpcn, seed=seed), _row("joint_bilateral", jbf, seed=seed),
                 _row("oidn_aux", oidn, "oidn", seed=seed)]
    (r,) = xr.ratio_rows(rows)
    assert r["default_relmse"] == pytest.approx(0.04)
    assert r["default/oidn_aux"] == pytest.approx(0.04 / 0.025)  # a ratio of the means
    assert r["default/best_classical"] == pytest.approx(0.8)
    assert (r["default/oidn_aux lowest seed"], r["default/oidn_aux highest seed"]) == \
        pytest.approx((1.0, 2.0))
    means = xr.seed_means(rows)
    assert len(means) == 3 and {m["seeds"] for m in means} == {2}


@pytest.mark.slow
@pytest.mark.skipif(not (importlib.util.find_spec("mitsuba") and importlib.util.find_spec("bpy")
                         and importlib.util.find_spec("pyoidn")),
                    reason="needs mitsuba, bpy and pyoidn")
def test_quick_set_renders_and_scores(tmp_path):
    args = ["--quick", "--set", str(tmp_path / "set"), "--out", str(tmp_path / "res")]
    xr.main(["--render", *args])
    rows = xr.main(args)
    methods = {(r["renderer"], r["method"].split()[0]) for r in rows}
    assert {("mitsuba", "oidn_aux"), ("cycles", "oidn_aux"), ("cycles", "kpcn")} <= methods
    assert all(np.isfinite(r["relmse"]) for r in rows)
    assert (tmp_path / "res" / "cross_renderer.md").is_file()
