"""Slow: the shipped MLP against the globally fitted joint bilateral on a scene and seeds it was
not trained on (the measured numbers come from ``python -m studies.mlp_eval``).

The global fit is the one training stored in the model's meta: ``jaxdenoise.fit`` (L-BFGS,
relMSE) on the model's own training renders, the start the network was trained from."""

import numpy as np
import pytest


@pytest.mark.slow
def test_mlp_beats_the_globally_fitted_filter_on_an_unseen_scene(tmp_path):
    from jaxdenoise import registry
    from jaxdenoise.mlp.train import render_examples
    from studies import mlp_eval as evaluate

    model, meta = registry.load_file(registry.shipped_path("mlp"))
    assert "thin" not in meta["scenes"] and meta["global_fit"]  # the start the net was trained from
    fitted = {k: np.asarray(v, np.float32) for k, v in meta["global_fit"].items()}
    kw = dict(size=meta["size"], ref_spp=meta["ref_spp"], cache_dir=str(tmp_path), quiet=True)
    test = render_examples(["thin"], [1, 4, 16], [7, 8], **kw)
    table = evaluate.score(model, fitted, test)
    for spp, row in table.items():
        assert row["mlp"] < row["fitted"], (spp, row)
