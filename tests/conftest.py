"""Shared fixtures. ``render_small``: small tracer renders, cached for the whole session."""

import pytest


@pytest.fixture(scope="session")
def render_small():
    """``render_small(scene="cornell", spp=4, seed=0, size=(32, 32)) -> tracer.Render``, cached
    per argument tuple; size is (height, width). Do not modify the returned arrays."""
    import tracer

    cache = {}

    def _render(scene="cornell", spp=4, seed=0, size=(32, 32)):
        key = (scene, spp, seed, tuple(size))
        if key not in cache:
            cache[key] = tracer.render(scene, spp=spp, seed=seed, height=size[0], width=size[1])
        return cache[key]

    return _render
