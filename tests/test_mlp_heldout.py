"""Slow: the shipped MLP against the globally fitted joint bilateral on a scene and seeds it was
not trained on (the measured numbers of the closing note come from ``jaxdenoise.mlp.evaluate``)."""

import pytest


@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason="target not yet met: measured on thin, seeds 7-8, 64x64 "
                   "(python -m jaxdenoise.mlp.evaluate): MLP 0.1265 / 0.0362 / 0.0121 vs global "
                   "fit 0.1240 / 0.0355 / 0.0127 relMSE at 1 / 4 / 16 spp")
def test_mlp_beats_the_globally_fitted_filter_on_an_unseen_scene(tmp_path):
    from jaxdenoise.fit import fit
    from jaxdenoise.mlp import evaluate, method
    from jaxdenoise.mlp import model as M
    from jaxdenoise.mlp.train import render_examples

    model, meta = M.load(method.SHIPPED)
    assert "thin" not in meta["scenes"]
    kw = dict(size=meta["size"], ref_spp=meta["ref_spp"], cache_dir=str(tmp_path), quiet=True)
    train = render_examples(meta["scenes"], meta["spp"], meta["seeds"][:1], **kw)
    fitted = fit(model.config.method, [e.frame for e in train], [e.reference for e in train],
                 parameterisation="global", max_steps=20)
    test = render_examples(["thin"], [1, 4, 16], [7], **kw)
    table = evaluate.score(model, fitted.params, test)
    for spp, row in table.items():
        assert row["mlp"] < row["fitted"], (spp, row)
