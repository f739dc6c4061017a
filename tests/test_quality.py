"""What users get: every method of the registry, at its defaults or as shipped, lowers the error
of a noisy render; the shipped learned models beat the classical filters on a scene they were
not trained on.

Renders: the tracer's ``thin`` and ``bounce`` (in no method's training data) and ``cornell``,
32x32, 4 spp, seed 11, against 512 spp (seed 12). Measured on these renders (relMSE, noisy /
denoised):

    thin:    kpcn 2.51x, layer_embedding 2.50x, bilateral 2.37x, gaussian 2.35x, mlp 2.33x,
             fitted:joint_bilateral 2.29x, joint_bilateral 1.92x, atrous 1.91x,
             svgf_spatial 1.86x
    cornell: kpcn 3.27x, svgf_spatial 2.53x, mlp 2.37x, fitted:joint_bilateral 2.09x,
             joint_bilateral 2.08x, bilateral 1.59x, layer_embedding 1.56x, atrous 1.44x;
             gaussian 0.03x
    bounce:  kpcn 20.0x, mlp 10.1x, fitted:joint_bilateral 6.95x, svgf_spatial 5.09x,
             atrous 4.22x, gaussian 2.98x, bilateral 1.94x, joint_bilateral 1.89x,
             layer_embedding 9.04x

The renders are seeded, so these numbers repeat; the thresholds are 80 % of them (rounded
down), room for another platform's floating point, so that a method that stops filtering, or
one that filters wrongly, fails. The Gaussian blur makes cornell worse: it spreads the
light's radiance (about 17) onto the dark ceiling around it, where relMSE divides by r^2 + 0.01;
it is held to thin and bounce only.
"""

import numpy as np
import pytest

from jaxdenoise import api, metrics, registry
from jaxdenoise.classical import NAMED
from jaxdenoise.frame import frame_from_render

SIZE = 32
LOWERS = {  # scene -> method -> the factor by which it must lower the noisy relMSE
    "thin": {"kpcn": 2.0, "layer_embedding": 1.95, "bilateral": 1.85, "gaussian": 1.85, "mlp": 1.85,
             "fitted:joint_bilateral": 1.8, "joint_bilateral": 1.5, "atrous": 1.5,
             "svgf_spatial": 1.45},
    "cornell": {"kpcn": 2.6, "svgf_spatial": 2.0, "fitted:joint_bilateral": 1.65, "mlp": 1.85,
                "joint_bilateral": 1.65, "bilateral": 1.25, "layer_embedding": 1.2,
                "atrous": 1.15},
    "bounce": {"kpcn": 15.9, "mlp": 8.0, "fitted:joint_bilateral": 5.5, "svgf_spatial": 4.0,
               "atrous": 3.35, "gaussian": 2.35, "bilateral": 1.55, "joint_bilateral": 1.5,
               "layer_embedding": 7.2},
}


@pytest.fixture(scope="module")
def renders():
    import tracer

    out = {}
    for scene in LOWERS:
        kw = dict(width=SIZE, height=SIZE, quiet=True)
        # with per-sample output (the pixel buffers are the same, bit for bit) for the
        # methods that read samples
        noisy = frame_from_render(tracer.render(scene, spp=4, seed=11, samples=True, **kw))
        ref = frame_from_render(tracer.render(scene, spp=512, seed=12, **kw)).color
        out[scene] = noisy, ref, {}
    return out


def _relmse(renders, scene, name):
    noisy, ref, done = renders[scene]
    if name not in done:
        d = registry.load(name)
        frame = noisy if "samples" in d.needs else noisy._replace(samples=None)
        done[name] = float(metrics.relmse(api.run(d, frame).color, ref))
    return done[name]


def test_every_registered_method_is_held_to_a_factor():
    assert all(set(m) == set(registry.names()) for m in (LOWERS["thin"], LOWERS["bounce"]))


@pytest.mark.parametrize("scene,name", [(s, n) for s, m in LOWERS.items() for n in m])
def test_method_lowers_the_error_of_a_noisy_render(renders, scene, name):
    noisy, ref, _ = renders[scene]
    before = float(metrics.relmse(noisy.color, ref))
    after = _relmse(renders, scene, name)
    assert before / after >= LOWERS[scene][name], (scene, name, before, after)


def _best_classical(renders, scene):
    return min(_relmse(renders, scene, n) for n in NAMED)


def test_shipped_kpcn_beats_every_classical_filter_on_an_unseen_scene(renders):
    assert _relmse(renders, "thin", "kpcn") < _best_classical(renders, "thin")


THIN_MISS = pytest.mark.xfail(
    strict=True, reason="measured: on thin the plain bilateral (0.0444 at 32x32) beats the "
    "shipped MLP (0.0450) and the fitted joint bilateral (0.0459), both trained on rooms and "
    "procedural scenes with thin objects; a joint bilateral fitted on thin itself reaches "
    "0.0428 only with its normal and depth guides off, which the rooms need")


@pytest.mark.parametrize("scene", ["bounce", pytest.param("thin", marks=THIN_MISS)])
@pytest.mark.parametrize("name", ["mlp", "fitted:joint_bilateral"])
def test_shipped_mlp_and_fitted_filter_beat_every_classical_filter_on_an_unseen_scene(
        renders, name, scene):
    assert _relmse(renders, scene, name) < _best_classical(renders, scene)


def test_shipped_layer_embedding_beats_every_classical_filter_on_an_unseen_scene(renders):
    # trained on procedural scenes only; on thin and cornell it is behind (the figures above)
    assert _relmse(renders, "bounce", "layer_embedding") < _best_classical(renders, "bounce")


# The sequence model (``jaxdenoise.rae``, trained on procedural scenes only) on whiteroom's
# moving camera, 32x32, 6 frames at 1 spp against 256 spp, relMSE over the sequence, measured:
# RAE 0.094; per frame at their defaults gaussian 0.750, atrous 1.40, bilateral 1.54,
# joint_bilateral 1.55, svgf_spatial 1.84 (the noisy input's: the tracer's variance of one
# sample is 0, so SVGF's luminance test keeps every pixel as it is); noisy 1.84. SVGF + TAA, a
# temporal method, is ahead of the RAE (``studies/results/learned_temporal.md``).
RAE_LOWERS = 15.7  # 80 % of the measured 19.6x


def test_shipped_rae_beats_every_classical_filter_on_an_unseen_sequence():
    import tracer
    from jaxdenoise.temporal import filter_sequence

    kw = dict(width=SIZE, height=SIZE, quiet=True)
    noisy = [frame_from_render(tracer.render("whiteroom", spp=1, seed=21 + f, frame=f, **kw))
             for f in range(6)]
    ref = np.stack([frame_from_render(tracer.render("whiteroom", spp=256, seed=50 + f, frame=f,
                                                    **kw)).color for f in range(6)])
    rel = lambda x: float(metrics.relmse(np.asarray(x), ref))  # noqa: E731
    rae = rel(filter_sequence(registry.load("rae"), noisy).color)
    assert rel(np.stack([f.color for f in noisy])) / rae >= RAE_LOWERS
    for name in NAMED:
        d = registry.load(name)
        per_frame = np.stack([api.run(d, f).color for f in noisy])  # every buffer there
        assert rae < rel(per_frame), name
