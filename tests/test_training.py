"""The one training loop (jaxdenoise.training): resume after an interruption or a kill reaches
the weights of an uninterrupted run of the same seed. A toy least-squares model keeps the
compilations to a second."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import jax.numpy as jnp
import numpy as np
import pytest

from jaxdenoise.training import Adam, LBFGSRounds, fit_weights

X = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
Y = X @ np.array([1.0, -2.0, 0.5], np.float32)


def _loss(w, batch):
    x, y = batch
    return jnp.mean((x @ w["w"] - y) ** 2)


def _batch(rng):
    idx = rng.integers(0, len(X), 8)
    return X[idx], Y[idx]


def _val(w):
    return float(_loss(w, (X, Y)))


W0 = {"w": jnp.zeros(3, jnp.float32)}


@pytest.mark.parametrize("opt", [Adam(lr=0.3), LBFGSRounds(iters=2)], ids=["adam", "lbfgs"])
def test_resume_after_an_interruption_gives_the_uninterrupted_weights(tmp_path, opt):
    kw = dict(optimizer=opt, eval_every=2, patience=100, seed=3, quiet=True)
    whole, hist = fit_weights(W0, _loss, _batch, _val, steps=8, **kw)
    ck = str(tmp_path / "ck.jdn")
    fit_weights(W0, _loss, _batch, _val, steps=4, checkpoint=ck, **kw)   # stops at step 4
    resumed, rhist = fit_weights(W0, _loss, _batch, _val, steps=8, checkpoint=ck, resume=True,
                                 **kw)
    np.testing.assert_array_equal(np.asarray(resumed["w"]), np.asarray(whole["w"]))
    assert rhist.step == hist.step and rhist.val == hist.val and rhist.steps == 8
    assert min(hist.val) < 0.05 * hist.val[0]  # it trains (Adam: 0.018, L-BFGS: 3e-14)
    assert sorted(os.listdir(tmp_path)) == ["ck.jdn"]  # no stray temporaries


def test_a_diverged_evaluation_goes_back_to_the_best_weights():
    bad = {"n": 0}

    def val(w):  # the second evaluation looks like a blow-up
        bad["n"] += 1
        return 1e9 if bad["n"] == 2 else _val(w)

    best, hist = fit_weights(W0, _loss, _batch, val, optimizer=Adam(lr=0.05), steps=4,
                             eval_every=1, patience=10, undo_above=2.0, quiet=True)
    assert hist.val[1] == 1e9 and hist.best_step != 1


SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    import test_training as T
    from jaxdenoise.training import Adam, fit_weights

    def slow_batch(rng):
        time.sleep(0.05)
        return T._batch(rng)

    fit_weights(T.W0, T._loss, slow_batch, T._val, optimizer=Adam(lr=0.05), steps=400,
                eval_every=5, patience=1000, seed=7, checkpoint={ck!r}, quiet=True)
""")


def test_kill_training_then_resume(tmp_path):
    """SIGKILL a training process once it has checkpointed, resume here: the weights of an
    uninterrupted run."""
    ck = str(tmp_path / "ck.jdn")
    script = SCRIPT.format(tests=os.path.dirname(__file__), ck=ck)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not os.path.exists(ck) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    time.sleep(0.3)  # let it run past a checkpoint or two (40 steps = 8 of them, 2 s)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert os.path.exists(ck), proc.stderr.read()
    from jaxdenoise.store import read_header
    killed_at = read_header(ck)["meta"]["history"]["steps"]   # a complete checkpoint
    assert 0 < killed_at < 40
    kw = dict(optimizer=Adam(lr=0.05), eval_every=5, patience=1000, seed=7, quiet=True)
    resumed, rhist = fit_weights(W0, _loss, _batch, _val, steps=40, checkpoint=ck,
                                 resume=True, **kw)
    whole, hist = fit_weights(W0, _loss, _batch, _val, steps=40, **kw)
    assert rhist.steps == 40 and rhist.step == hist.step
    np.testing.assert_array_equal(np.asarray(resumed["w"]), np.asarray(whole["w"]))
