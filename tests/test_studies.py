"""Smoke tests of the studies: each runs on a tiny size (``--quick``) into a tmp folder and
writes its Markdown, CSV and PNGs; plus the helpers of ``studies.common``. The heavier ones
(fits inside) are slow-marked."""

import csv
import math

import numpy as np
import pytest

from studies import common


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("render_cache")


def _run(module, tmp_path, cache, *extra):
    out = tmp_path / "results"
    module.main(["--quick", "--out", str(out), "--cache", str(cache), *extra])
    return out


def _csv(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_pareto_and_table(tmp_path):
    pts = [(1.0, 5.0), (2.0, 3.0), (3.0, 4.0), (0.5, 9.0), (4.0, 1.0)]
    assert common.pareto(pts) == [3, 0, 1, 4]
    md = common.write_table([{"a": 1, "b": 0.5}, {"a": 2, "b": float("nan")}], ["a", "b"],
                            tmp_path / "t.csv")
    assert md.splitlines()[0] == "| a | b |" and "| 2 | nan |" in md
    assert _csv(tmp_path / "t.csv")[0] == {"a": "1", "b": "0.5"}


def test_time_call_separates_compile():
    import jax
    import jax.numpy as jnp
    t = common.time_call(jax.jit(lambda x: jnp.sin(x) * 2), jnp.ones(8), repeats=3)
    assert t["compile_s"] > 0 and len(t["runs"]) == 3 and t["median_s"] >= t["min_s"]
    np.testing.assert_allclose(t["result"], 2 * np.sin(1.0), rtol=1e-6)


def test_time_call_warm_executable_counts_first_call():
    import jax
    import jax.numpy as jnp
    first = common.time_call(jax.jit(lambda x: x + 1), jnp.ones(4), repeats=1)
    t = common.time_call(first["compiled"], jnp.ones(4), repeats=2, warmup=0)
    assert t["compile_s"] == 0 and len(t["runs"]) == 2
    np.testing.assert_array_equal(t["result"], 2.0)


def test_reference_floor_from_spp_scaling():
    from studies.frontier import reference_floor
    rows = [{"scene": "a", "method": "none", "spp": s, "relmse": 1.0 / s + 1.0 / 192}
            for s in (16, 64)]
    (r,) = reference_floor(rows, ["a"], (8, 8), ref_spp={"a": 192}, cache=None)
    assert r["none_spp"] == 64 and r["floor_from_none"] == pytest.approx(1.0 / 192)


def test_ablation_starts_and_moved():
    from studies.ablation import SCALES, moved, starts
    cands = dict(starts({"sigma_color": 1.0, "sigma_n": 32.0}, {"sigma_color": 0.2}))
    assert len(cands) == len(SCALES) + 1
    assert cands["x0.1"] == {"sigma_color": pytest.approx(0.1), "sigma_n": pytest.approx(3.2)}
    assert cands["previous fit"] == {"sigma_color": 0.2, "sigma_n": 32.0}
    assert moved({"a": 1.0}, {"a": 1.02}) and not moved({"a": 1.0}, {"a": 1.005})


def test_render_cache_round_trip(cache):
    f1, s1 = common.render_cached("cornell", spp=1, size=(8, 12), seed=3, cache=cache)
    f2, s2 = common.render_cached("cornell", spp=1, size=(8, 12), seed=3, cache=cache)
    assert f1.color.shape == (8, 12, 3) and s1 == s2
    np.testing.assert_array_equal(f1.color, f2.color)


def test_tracer_version_follows_code_not_docs(tmp_path):
    from tracer import cache as C
    src = tmp_path / "tracer"
    src.mkdir()
    (src / "__init__.py").write_text("from .a import f\n")
    (src / "a.py").write_text('"""Doc."""\n\ndef f(x):\n    """Doc."""\n    return x + 1\n')
    (src / "unused.py").write_text("y = 1\n")  # imported by nothing: not rendering code
    k0 = C.source_version(src)
    (src / "a.py").write_text('"""Other doc."""\n# a comment\n\ndef f(x):\n    return x + 1\n')
    (src / "unused.py").write_text("y = 2\n")
    assert C.source_version(src) == k0
    (src / "a.py").write_text("def f(x):\n    return x + 2\n")
    assert C.source_version(src) != k0
    assert C.tracer_version() == C.tracer_version()  # the real tracer, memoised
    assert "procedural.py" not in {f.name for f in C.rendering_modules()}


def test_header_names_machine_and_versions(tmp_path):
    rep = common.Report("x", tmp_path, {"size": "8x8"}, title="X")
    text = rep.write().read_text()
    assert "machine:" in text and "jax " in text and "numpy " in text and "size = 8x8" in text


def test_extremes_smoke(tmp_path, cache):
    from studies import extremes
    out = _run(extremes, tmp_path, cache)
    rows = _csv(out / "extremes.csv")
    assert len(rows) == 4 and all(r["finite"] == "True" for r in rows)
    assert all(float(r["error"]) < 1e-4 for r in rows)


@pytest.mark.slow
def test_extremes_oracle_matches_filters_on_typical_input():
    """The float64 oracle agrees with the library on every method (a check of the oracle)."""
    from studies import extremes
    frame = extremes.base_frame(6, 7)
    for name in extremes.METHODS:
        r = extremes.measure(name, frame, extremes.defaults(name))
        assert r["finite"] and r["grad_finite"] and r["error"] < 1e-4, (name, r)


def test_equivalent_spp():
    from studies.convergence import equivalent_spp
    spps = [1, 2, 4, 8]
    errs = [8.0, 4.0, 2.0, 1.0]
    assert equivalent_spp(spps, errs, 2.0) == (pytest.approx(4.0), False)
    assert equivalent_spp(spps, errs, 0.25) == (pytest.approx(32.0), True)


def test_frontier_smoke(tmp_path, cache):
    from studies import frontier
    out = _run(frontier, tmp_path, cache, "--methods", "none", "gaussian", "atrous_L1")
    rows = _csv(out / "frontier.csv")
    assert {r["method"] for r in rows} == {"none", "gaussian", "atrous_L1"}
    assert all(math.isfinite(float(r["relmse"])) for r in rows)
    assert (out / "frontier.png").stat().st_size > 0 and (out / "frontier_equal_time.csv").exists()


def test_peers_smoke(tmp_path, cache):
    from studies import peers
    out = _run(peers, tmp_path, cache)
    rows = _csv(out / "peers.csv")
    assert {"gaussian", "bilateral", "none"} <= {r["method"] for r in rows}
    assert set(peers.available()) <= {r["method"] for r in rows}


@pytest.mark.slow
def test_convergence_smoke(tmp_path, cache):
    from studies import convergence
    out = _run(convergence, tmp_path, cache)
    assert (out / "convergence.png").exists() and (out / "convergence_images.png").exists()


@pytest.mark.slow
def test_ablation_smoke(tmp_path, cache):
    from studies import ablation
    out = _run(ablation, tmp_path, cache)
    rows = _csv(out / "ablation.csv")
    assert [r["added"] for r in rows] == ["colour", "normal"]


@pytest.mark.slow
def test_samples_smoke(tmp_path, cache):
    from jaxdenoise import registry
    from studies import samples

    if not registry.shipped_path("layer_embedding").is_file():
        pytest.skip("no shipped layer-embedding model")
    out = _run(samples, tmp_path, cache, "--runs")
    rows = _csv(out / "samples.csv")
    # quick sizes: the numbers mean nothing, but every method ran on every scene and spp
    assert len(rows) == 6 and all(math.isfinite(float(r["layer_embedding"])) and
                                  math.isfinite(float(r["kpcn"])) for r in rows)
    assert (out / "samples_thin.png").exists()
