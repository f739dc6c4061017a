"""Weighted reservoir sampling: selection probabilities, merging, contribution weights."""

import numpy as np
import pytest
from scipy import stats

from tracer.reservoir import Reservoirs

N = 40_000  # reservoirs, each an independent trial
WEIGHTS = np.array([0.5, 3.0, 0.0, 1.0, 7.5, 2.0, 0.25, 5.0])


def _stream(rng, weights, ids):
    r = Reservoirs.empty(N, {"id": np.zeros(0, np.int64)})
    for w, i in zip(weights, ids):
        r.update({"id": np.full(N, i)}, np.full(N, w), np.full(N, w), rng.random(N))
    return r


def test_stream_keeps_each_candidate_with_probability_proportional_to_weight():
    rng = np.random.default_rng(1)
    r = _stream(rng, WEIGHTS, range(len(WEIGHTS)))
    counts = np.bincount(r.sample["id"], minlength=len(WEIGHTS))
    assert counts[2] == 0  # a zero-weight candidate is never kept
    live = WEIGHTS > 0
    expected = N * WEIGHTS[live] / WEIGHTS.sum()
    p = stats.chisquare(counts[live], expected).pvalue
    assert p > 1e-3, (counts, expected)
    np.testing.assert_allclose(r.w_sum, WEIGHTS.sum())
    np.testing.assert_array_equal(r.M, len(WEIGHTS))


def test_merge_equals_one_stream_over_both_inputs():
    rng = np.random.default_rng(2)
    ids = np.arange(len(WEIGHTS))
    a = _stream(rng, WEIGHTS[:3], ids[:3])
    b = _stream(rng, WEIGHTS[3:], ids[3:])
    for r in (a, b):
        r.finalize()
    merged = Reservoirs.empty(N, a.sample)
    merged.merge(a, a.p_hat, rng.random(N))  # same target everywhere: weight = w_sum
    merged.merge(b, b.p_hat, rng.random(N))
    one = _stream(rng, WEIGHTS, ids)
    np.testing.assert_allclose(merged.w_sum, one.w_sum)
    np.testing.assert_array_equal(merged.M, one.M)
    table = np.stack([np.bincount(merged.sample["id"], minlength=8),
                      np.bincount(one.sample["id"], minlength=8)])
    table = table[:, table.sum(0) > 0]
    assert stats.chi2_contingency(table).pvalue > 1e-3, table


def test_contribution_weight_is_unbiased_for_the_integral():
    # RIS: E[f(y) W] = sum_x f(x) for candidates x_i ~ p (here p uniform over 8 ids).
    rng = np.random.default_rng(3)
    f = np.array([1.0, 0.0, 2.0, 4.0, 0.5, 3.0, 1.5, 0.1])
    p_hat = f + 0.5  # a target that differs from f
    r = Reservoirs.empty(N, {"id": np.zeros(0, np.int64)})
    for _ in range(4):
        x = rng.integers(0, 8, N)
        r.update({"id": x}, p_hat[x] / (1 / 8), p_hat[x], rng.random(N))
    r.finalize()
    est = f[r.sample["id"]] * r.W
    assert abs(est.mean() - f.sum()) < 4 * est.std() / np.sqrt(N)


def test_masked_merge_and_empty_finalize():
    r = Reservoirs.empty(3, {"id": np.zeros(0, np.int64)})
    r.finalize()
    np.testing.assert_array_equal(r.W, 0.0)  # no sample: W = 0, not NaN
    o = Reservoirs.empty(3, r.sample)
    o.update({"id": np.array([4, 5, 6])}, np.ones(3), np.ones(3), np.zeros(3))
    o.finalize()
    w = r.merge(o, np.ones(3), np.zeros(3), mask=np.array([True, False, True]))
    np.testing.assert_array_equal(w, [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(r.M, [1.0, 0.0, 1.0])
    np.testing.assert_array_equal(r.sample["id"], [4, 0, 6])
    r.finalize(z=np.array([2.0, 0.0, 1.0]))
    np.testing.assert_array_equal(r.W, [0.5, 0.0, 1.0])


@pytest.mark.parametrize("bad", [np.inf, np.nan])
def test_nonfinite_weight_rejected(bad):
    r = Reservoirs.empty(2, {"id": np.zeros(0, np.int64)})
    with pytest.raises(ValueError, match="weight"):
        r.update({"id": np.array([1, 2])}, np.array([1.0, bad]), np.ones(2), np.zeros(2))
