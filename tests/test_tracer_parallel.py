"""The render's parallel pipelines: forked children give the one-pipeline result, and their
failures surface in the parent."""

import os

import numpy as np
import pytest

import tracer
from tracer.render import _blocks, _parallel


def test_two_pipelines_match_one():
    # two blocks: one per pipeline (the second in a child process); a pixel's statistics come
    # from one pipeline in sample order, so the pipeline count changes no bit
    assert len(_blocks(128 * 128, 4, 2)) == 2
    kw = dict(spp=4, width=128, height=128, seed=5)
    one, two = (tracer.render("cornell", threads=t, **kw) for t in (1, 2))
    for field in one.frame._fields:
        assert np.array_equal(getattr(one.frame, field), getattr(two.frame, field)), field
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


@pytest.mark.parametrize("npix, spp, blocks", [(256 * 256, 16, 32), (64 * 64, 1024, 8),
                                               (32 * 32, 4, 1), (1, 100, 1)])
def test_blocks_cover_the_image_in_full_batches(npix, spp, blocks):
    got = _blocks(npix, spp, 2)
    assert len(got) == blocks
    assert [p0 for p0, _, _ in got] == list(np.cumsum([0] + [c for _, c, _ in got]))[:-1]
    assert sum(c for _, c, _ in got) == npix
    assert all(c * min(per, spp) <= max(1 << 15, c) for _, c, per in got)


def test_a_pipeline_whose_fork_fails_runs_in_the_parent(monkeypatch):
    def no_fork():
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(os, "fork", no_fork)
    done = []
    _parallel(done.append, 3)
    assert done == [0, 1, 2]
