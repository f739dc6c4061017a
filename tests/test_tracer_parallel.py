"""The render's parallel pipelines: forked children give the one-pipeline result, and their
failures surface in the parent."""

import os

import numpy as np
import pytest

import tracer
from tracer.render import _batches, _parallel


def test_two_pipelines_match_one():
    # two batches: one per pipeline (the second in a child process)
    assert len(_batches(128 * 128, 4)) == 2
    kw = dict(spp=4, width=128, height=128, seed=5)
    one, two = (tracer.render("cornell", threads=t, **kw) for t in (1, 2))
    for field in one.frame._fields:
        a, b = getattr(one.frame, field), getattr(two.frame, field)
        assert a.dtype == b.dtype and np.allclose(a, b, rtol=1e-5, atol=1e-7), field
    assert two.frame.variance.max() > 0
    assert 0 < two.stats["embree_share"] < 1


@pytest.mark.skipif(not hasattr(os, "fork"), reason="pipelines are threads without fork")
def test_a_failing_child_pipeline_raises_in_the_parent():
    done = []

    def work(k):
        if k == 1:
            raise ValueError("boom in pipeline 1")
        done.append(k)

    with pytest.raises(RuntimeError, match="boom in pipeline 1"):
        _parallel(work, 2)
    assert done == [0]  # the parent's own pipeline ran to the end


def test_a_failing_parent_pipeline_raises_its_own_error():
    def work(k):
        if k == 0:
            raise KeyError("parent")

    with pytest.raises(KeyError, match="parent"):
        _parallel(work, 3)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="pipelines are threads without fork")
def test_forking_after_jax_started_its_threads_warns_nothing_and_works():
    import warnings

    import jax.numpy as jnp

    jnp.ones(3).block_until_ready()  # JAX's runtime (and its fork warning hook) is up
    seen = np.zeros(2)

    def work(k):
        if k == 1:
            raise ValueError(f"child ran: {k}")
        seen[k] = 1

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RuntimeError, match="child ran: 1"):
            _parallel(work, 2)
    assert seen[0] == 1


def test_a_pipeline_whose_fork_fails_runs_in_the_parent(monkeypatch):
    def no_fork():
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(os, "fork", no_fork)
    done = []
    _parallel(done.append, 3)
    assert done == [0, 1, 2]
