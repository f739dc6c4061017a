"""The render's parallel pipelines: forked children give the one-pipeline result, and their
failures surface in the parent."""

import os

import numpy as np
import pytest

import tracer
from tracer.render import pixel_blocks
from tracer.workers import parallel


def test_two_pipelines_match_one():
    # two blocks: one per pipeline (the second in a child process); a pixel's statistics come
    # from one pipeline in sample order, so the pipeline count changes no bit
    assert len(pixel_blocks(128 * 128, 4, 2)) == 2
    kw = dict(spp=4, width=128, height=128, seed=5)
    one, two = (tracer.render("cornell", threads=t, **kw) for t in (1, 2))
    for field in one.buffers:
        assert np.array_equal(one.buffers[field], two.buffers[field]), field
    assert two.buffers["variance"].max() > 0
    assert 0 < two.stats["embree_share"] < 1


@pytest.mark.skipif(not hasattr(os, "fork"), reason="pipelines are threads without fork")
def test_a_failing_child_pipeline_raises_in_the_parent():
    done = []

    def work(k):
        if k == 1:
            raise ValueError("boom in pipeline 1")
        done.append(k)

    with pytest.raises(RuntimeError, match="boom in pipeline 1"):
        parallel(work, 2)
    assert done == [0]  # the parent's own pipeline ran to the end


def test_a_failing_parent_pipeline_raises_its_own_error():
    def work(k):
        if k == 0:
            raise KeyError("parent")

    with pytest.raises(KeyError, match="parent"):
        parallel(work, 3)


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
            parallel(work, 2)
    assert seen[0] == 1


@pytest.mark.parametrize("npix, spp, blocks", [(256 * 256, 16, 32), (64 * 64, 1024, 8),
                                               (32 * 32, 4, 1), (1, 100, 1)])
def test_blocks_cover_the_image_in_full_batches(npix, spp, blocks):
    got = pixel_blocks(npix, spp, 2)
    assert len(got) == blocks
    assert [p0 for p0, _, _ in got] == list(np.cumsum([0] + [c for _, c, _ in got]))[:-1]
    assert sum(c for _, c, _ in got) == npix
    assert all(c * min(per, spp) <= max(1 << 15, c) for _, c, per in got)


def test_a_pipeline_whose_fork_fails_runs_in_the_parent(monkeypatch):
    def no_fork():
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(os, "fork", no_fork)
    done = []
    parallel(done.append, 3)
    assert done == [0, 1, 2]


def _same(a, b):
    for field in a.buffers:
        assert np.array_equal(a.buffers[field], b.buffers[field]), field


@pytest.mark.skipif(not hasattr(os, "fork"), reason="a pool forks its pipelines")
def test_a_pool_gives_the_forked_renders_bit_for_bit_and_outlives_them():
    from tracer.scenes import cornell

    sc = cornell()
    kw = dict(spp=4, width=128, height=128)
    assert len(pixel_blocks(128 * 128, 4, 2)) == 2  # the child traces one of them
    with tracer.Pipelines(sc, 2) as pool:
        for seed in (1, 2):  # the second render reuses the children of the first
            got = tracer.render(sc, seed=seed, pool=pool, **kw)
            _same(got, tracer.render(sc, seed=seed, threads=2, **kw))
            assert got.stats["pipelines"] == 2 and got.stats["cpu_seconds"] > 0
        (pid, _, _), = pool.children
        os.kill(pid, 9)  # a child that died between renders is forked again
        os.waitpid(pid, 0)
        bigger = dict(kw, width=160)  # and so are children whose statistics are too small
        _same(tracer.render(sc, seed=3, pool=pool, **bigger),
              tracer.render(sc, seed=3, threads=1, **bigger))
        assert pool.children[0][0] != pid
    assert pool.children == []
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, 0)


def test_a_pool_is_for_the_scene_it_was_made_for():
    from tracer.scenes import cornell, thin

    with tracer.Pipelines(cornell(), 1) as pool:
        with pytest.raises(ValueError, match="made for scene 'cornell'"):
            tracer.render(thin(), spp=1, width=8, height=8, pool=pool)
    with pytest.raises(ValueError, match="count must be"):
        tracer.Pipelines(cornell(), 0)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="a pool forks its pipelines")
def test_a_failing_pool_child_raises_in_the_parent_and_is_replaced(monkeypatch):
    import tracer.pipelines as pipelines
    from tracer.scenes import cornell

    real = pipelines.run_pipeline

    def flaky(k, *args, **kwargs):
        if k == 1 and os.environ.get("TRACER_TEST_BOOM") == "1":
            raise ValueError("boom in a pool child")
        return real(k, *args, **kwargs)

    monkeypatch.setattr(pipelines, "run_pipeline", flaky)  # the children are forked copies
    monkeypatch.setenv("TRACER_TEST_BOOM", "1")
    sc = cornell()
    with tracer.Pipelines(sc, 2) as pool:
        with pytest.raises(RuntimeError, match="boom in a pool child"):
            tracer.render(sc, spp=4, width=64, height=32, pool=pool)
        assert pool.children == []  # killed: the next render forks new ones
        monkeypatch.setenv("TRACER_TEST_BOOM", "0")
        tracer.render(sc, spp=4, width=64, height=32, pool=pool)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="a pool forks its pipelines")
def test_a_pool_carries_a_light_table_and_a_first_vertex_estimate_to_its_children():
    from tracer.scenes import get_scene

    sc = get_scene("manylights")
    kw = dict(spp=4, width=128, height=128, seed=1, max_depth=2)
    assert len(pixel_blocks(128 * 128, 4, 2)) == 2  # the child traces one
    with tracer.Pipelines(sc, 2) as pool:
        for lights in ("uniform", "ris"):  # the Lights table, the direct0 array: pickled
            _same(tracer.render(sc, lights=lights, pool=pool, **kw),
                  tracer.render(sc, lights=lights, threads=1, **kw))


@pytest.mark.skipif(not hasattr(os, "fork"), reason="a pool forks its pipelines")
def test_two_live_pools_close_without_waiting_on_each_other():
    """A child forked for one pool must not hold the other pool's job pipe: that pool's
    children would never see it close, and its close() would wait for them forever."""
    import threading

    from tracer.scenes import cornell

    sc = cornell()
    kw = dict(spp=4, width=128, height=128)
    first, second = tracer.Pipelines(sc, 2), tracer.Pipelines(sc, 2)
    try:
        want = tracer.render(sc, pool=first, seed=1, **kw)
        tracer.render(sc, pool=second, seed=1, **kw)  # forks its child after first's
        closing = threading.Thread(target=first.close)
        closing.start()
        closing.join(20)
        assert not closing.is_alive(), "closing one pool waited on the other pool's child"
        _same(tracer.render(sc, pool=second, seed=1, **kw), want)
    finally:
        second.close(kill=True)
