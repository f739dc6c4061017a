"""The tracer benchmark's stage profile: exclusive times that add up, wrappers undone."""

import numpy as np

from tracer import integrator, workers


def test_stage_profile_adds_up_and_restores_the_tracer():
    from studies.bench_tracer import stage_profile

    before = integrator.uniform2, workers.trace
    rows = dict(stage_profile(size=16, spp=2, max_depth=3))
    assert {"whole render", "embree", "trace", "uniform2", "render loop"} <= set(rows)
    parts = sum(v for k, v in rows.items() if k != "whole render")
    assert np.isclose(parts, rows["whole render"], rtol=1e-6)
    assert all(v >= 0 for k, v in rows.items() if k != "render loop")
    assert (integrator.uniform2, workers.trace) == before
