"""Fitting: losses, parameterisations, every solver on a known answer, agreement of jaxopt and
optimistix, held-out gains on tracer renders, stability, model selection, saved params.

Kept small: 16x16 renders and one method per role, so that compiled code is shared between
tests (``jaxdenoise.fit`` caches the compiled objective per method, parameterisation and loss).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise import fit as F
from jaxdenoise import metrics
from jaxdenoise.classical import Bilateral, JointBilateral
from jaxdenoise.fit import losses
from jaxdenoise.fit import parameterisation as pz
from jaxdenoise.frame import frame_from_render

SIZE = (16, 16)
TRUE = {"sigma_s": 1.2, "sigma_color": 0.3}     # bilateral parameters to recover
START = {"sigma_s": 0.8, "sigma_color": 0.8}


@pytest.fixture(scope="module")
def cornell(render_small):
    noisy = [frame_from_render(render_small("cornell", spp=4, seed=s, size=SIZE)) for s in range(3)]
    ref = render_small("cornell", spp=64, seed=99, size=SIZE).buffers["color"]
    return noisy, ref


@pytest.fixture(scope="module")
def known(cornell):
    """A target made by the bilateral method itself with TRUE parameters."""
    frame = cornell[0][0]
    target = Bilateral(**TRUE)(frame).color
    return frame, np.asarray(target)


def test_residual_form_is_the_metric():
    rng = np.random.default_rng(0)
    x, r = rng.random((2, 5, 6, 3)).astype(np.float32) * 3
    for name, metric in (("relmse", metrics.relmse), ("mse", metrics.mse)):
        assert float(losses.value(x, r, name)) == pytest.approx(float(metric(x, r)), rel=1e-5)
    assert float(losses.value(x, r, "l1")) == pytest.approx(np.abs(x - r).mean(), abs=2e-3)
    assert np.isfinite(float(losses.value(x, r, "tonemapped_mse")))
    with pytest.raises(ValueError, match="unknown loss"):
        losses.residual(x, r, "huber")


def test_parameterisations_stay_inside_bounds_and_round_trip():
    p0 = {"a": jnp.float32(2.0), "b": jnp.asarray([1.0, 0.5, 0.25])}
    for kind, shapes in (("global", {"a": (), "b": ()}), ("per_level", {"a": (), "b": (3,)}),
                         ("tiles", {"a": (8, 10), "b": (3, 8, 10)}),
                         ("pixel", {"a": (8, 10), "b": (3, 8, 10)})):
        p = pz.make(kind, p0, (8, 10), tiles=(2, 3))
        to_params = jax.jit(p.params)
        got = to_params(p.init(p0))
        assert {k: v.shape for k, v in got.items()} == shapes
        assert float(got["a"].mean()) == pytest.approx(2.0, rel=1e-3)
        for z in (jnp.full(p.size, -1e4), jnp.full(p.size, 1e4)):   # any z: finite, bounded
            for v in to_params(z).values():
                assert np.all(np.isfinite(v)) and np.all(v >= 1e-4 * 0.999) and np.all(v <= 1e4 * 1.001)
    pix = pz.make("pixel", p0, (8, 10))
    assert float(jnp.sum(pix.penalty(pix.init(p0)) ** 2)) < 1e-10   # constant map: no penalty
    with pytest.raises(ValueError, match="bounds"):
        pz.make("global", p0, (8, 10), bounds=(1.0, 0.5))
    with pytest.raises(ValueError, match="positive"):
        pz.make("global", p0, (8, 10)).init({"a": -1.0, "b": 1.0})


@pytest.mark.parametrize("solver", list(F.SOLVERS))
def test_every_solver_recovers_known_parameters(known, solver):
    frame, target = known
    res = F.fit("bilateral", [frame], [target], params0=START, solver=solver, max_steps=200,
                tol=1e-9)
    for k, v in TRUE.items():   # stated tolerance: 2 % relative
        assert float(res.params[k]) == pytest.approx(v, rel=0.02), (solver, res.report["message"])
    assert res.report["train_loss"] < 1e-3 * res.report["initial_loss"]
    assert res.report["iterations"] == len(res.report["loss_history"]) - 1


def test_jaxopt_and_optimistix_reach_the_same_optimum(cornell):
    noisy, ref = cornell
    out = {s: F.fit("bilateral", noisy[:1], [ref], params0=START, solver=s, max_steps=60,
                    tol=1e-9) for s in ("lm", "optx_lm", "lbfgs", "optx_bfgs")}
    losses_ = [r.report["train_loss"] for r in out.values()]
    assert max(losses_) <= min(losses_) * (1 + 1e-3), losses_          # same optimum value
    for a, b in (("lm", "optx_lm"), ("lbfgs", "optx_bfgs")):
        assert float(out[a].params["sigma_s"]) == pytest.approx(
            float(out[b].params["sigma_s"]), rel=0.05)


def test_forward_jacobian_through_custom_vjp_filters_is_exact(cornell):
    """Least-squares solvers take the Jacobian by forward mode through the filters' primal code
    (their custom VJPs are reverse-only): it must equal the reverse-mode Jacobian, with a-trous'
    custom VJP inside its level scan and the bilateral's in its tap scan (small, cheap filters:
    the same weighted sum the methods use)."""
    from jaxdenoise import filters
    from jaxdenoise.fit.forward import without_custom_vjp
    frame = jax.tree.map(lambda a: a[:8, :8], cornell[0][0])
    guides = {"normal": frame.normal, "depth": frame.depth}
    fns = (lambda s: filters.atrous(frame.color, guides, {"sigma_color": s[0], "sigma_n": s[1],
                                                          "sigma_depth": s[0]}, levels=2),
           lambda s: filters.bilateral(frame.color, s[0], s[1], radius=1))
    s = jnp.array([0.7, 1.3])
    for f in fns:
        rev = jax.jacrev(f)(s)
        fwd = jax.jit(jax.jacfwd(without_custom_vjp(f)))(s)
        np.testing.assert_allclose(fwd, rev, rtol=1e-4, atol=1e-6 * float(jnp.abs(rev).max()))
        np.testing.assert_allclose(without_custom_vjp(f)(s), f(s), rtol=1e-6, atol=1e-7)
        with pytest.raises(TypeError):  # what it works around: no forward mode through it
            jax.jacfwd(f)(s)


def test_lbfgs_line_search_reaches_the_atrous_optimum(render_small):
    """jaxopt's default unit step cap made the zoom line search fail early on a-trous
    (gradients ~1e-2; at 32x32 it stopped at relMSE 0.0532 after 7 iterations): L-BFGS must now
    converge to the optimistix BFGS optimum (0.0498). At the optimum, where the loss changes
    below float32's resolution, its line search may still end with "no further decrease"."""
    noisy = frame_from_render(render_small("cornell", spp=4, seed=0, size=(32, 32)))
    ref = render_small("cornell", spp=64, seed=99, size=(32, 32)).buffers["color"]
    out = {s: F.fit("atrous", [noisy], [ref], solver=s, max_steps=60, tol=1e-7)
           for s in ("lbfgs", "optx_bfgs")}
    assert out["lbfgs"].report["iterations"] > 7
    lb, bf = (out[s].report["train_loss"] for s in ("lbfgs", "optx_bfgs"))
    assert lb <= bf * (1 + 1e-3), (lb, bf)


def test_fitted_beats_defaults_on_held_out_seed_and_other_scene(render_small, cornell):
    noisy, ref = cornell
    other = frame_from_render(render_small("whiteroom", spp=4, seed=5, size=SIZE))
    other_ref = render_small("whiteroom", spp=64, seed=98, size=SIZE).buffers["color"]
    res = F.fit("joint_bilateral", noisy[:2], [ref, ref], solver="lbfgs", max_steps=25,
                held_out=([noisy[2]], [ref]))
    assert isinstance(res.denoiser, JointBilateral)
    assert res.report["held_out_loss"] < res.report["held_out_initial_loss"]
    assert F.evaluate(res.denoiser, None, [other], [other_ref]) < \
        F.evaluate(JointBilateral(), None, [other], [other_ref])


@pytest.mark.parametrize("start", [{"sigma_s": 1e-4, "sigma_color": 1e4},
                                   {"sigma_s": 1e4, "sigma_color": 1e-4}])
def test_starts_at_the_range_ends_never_give_nan(known, start):
    frame, target = known
    res = F.fit("bilateral", [frame], [target], params0=start, solver="lbfgs", max_steps=15)
    assert all(np.all(np.isfinite(v)) for v in res.params.values())
    assert math.isfinite(res.report["train_loss"]) and res.report["message"]
    assert res.report["train_loss"] <= res.report["initial_loss"]


@pytest.mark.parametrize("value", [0.0, 0.7])
def test_black_and_constant_images_give_finite_parameters(cornell, value):
    frame = cornell[0][0]
    c = np.full_like(frame.color, value)   # same buffers as the other tests: no recompilation
    flat = frame._replace(color=c, direct=c / 2, indirect=c / 2)
    for solver in ("lbfgs", "lm"):
        res = F.fit("bilateral", [flat], [c], solver=solver, max_steps=5)
        assert all(np.all(np.isfinite(v)) for v in res.params.values()), solver
        assert res.report["train_loss"] <= res.report["initial_loss"] + 1e-12
        assert res.report["train_loss"] < 1e-4


def test_bad_inputs_are_named(cornell):
    noisy, ref = cornell
    with pytest.raises(ValueError, match="one reference per frame"):
        F.fit("bilateral", noisy[:2], [ref])
    with pytest.raises(ValueError, match="NaN"):
        F.fit("bilateral", noisy[:1], [np.full_like(ref, np.nan)])
    with pytest.raises(ValueError, match="unknown solver"):
        F.fit("bilateral", noisy[:1], [ref], solver="adam")
    with pytest.raises(ValueError, match="unknown parameterisation"):
        F.fit("bilateral", noisy[:1], [ref], parameterisation="per_object")


def test_model_selection_reports_every_candidate_and_keeps_the_simplest(cornell):
    noisy, ref = cornell
    sel = F.select_model("bilateral", noisy[:1], [ref], [noisy[2]], [ref],
                         kinds=("global", "tiles"), max_steps=15, tol=0.02)
    kinds = [(c["guides"], c["kind"]) for c in sel.candidates]
    assert kinds[0] == ((), "global") and any(k == "tiles" for _, k in kinds)
    assert [c["n_params"] for c in sel.candidates][:2] == [1, 2]
    best = min(c["held_out_loss"] for c in sel.candidates)
    assert sel.kept["held_out_loss"] <= best * 1.02
    assert all(c["n_params"] >= sel.kept["n_params"] for c in sel.candidates
               if c["held_out_loss"] <= best * 1.02)
    assert "| kept |" in sel.table()
