"""The one training loop (jaxdenoise.training): resume after an interruption or a kill reaches
the weights of an uninterrupted run of the same seed. A toy least-squares model keeps the
compilations to a second."""

import json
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


SHARDED = textwrap.dedent("""
    import json, sys
    sys.path.insert(0, {tests!r})
    import jax, jax.numpy as jnp
    import test_training as T
    from jax.sharding import PartitionSpec
    from jaxdenoise.training import Adam, LBFGSRounds, fit_weights, mesh_of, objective

    def scaled(w, model, batch, margin):  # model: a (3,) scale, travelling with the batch
        x, y = batch
        return jnp.mean((x @ (w["w"] * model) - y) ** 2)

    seen = []
    ndev = lambda a: len(a.sharding.device_set) if hasattr(a, "sharding") else 1
    whole = lambda a: a.sharding.is_fully_replicated if hasattr(a, "sharding") else True

    class Spy(Adam):  # records where the loop put each step's arrays
        def update(self, loss, weights, state, batch, **kw):
            model, (x, _) = batch
            seen.append(dict(batch_devices=ndev(x),
                             split=getattr(x, "sharding", None) is not None
                             and x.sharding.spec == PartitionSpec("batch"),
                             model_replicated=whole(model), weights_devices=ndev(weights["w"]),
                             weights_replicated=whole(weights["w"])))
            return super().update(loss, weights, state, batch, **kw)

    scale = jnp.array([1.0, 0.5, 2.0])
    loss = objective(scaled, 0)
    out = dict(devices=jax.local_device_count())
    for key, opt in [("adam", Spy(lr=0.3)), ("lbfgs", LBFGSRounds(iters=2))]:
        w, h = fit_weights(T.W0, loss, lambda rng: (scale, T._batch(rng)),
                           lambda w: float(loss(w, (scale, (T.X, T.Y)))), optimizer=opt,
                           steps=6, eval_every=2, patience=100, seed=3, quiet=True)
        out[key] = dict(val=h.val, train=h.train, returned_on=len(w["w"].sharding.device_set))
    out["seen"] = seen[0]
    import os, tempfile
    ck = os.path.join(tempfile.mkdtemp(), "ck.jdn")  # resume on these devices
    kw = dict(optimizer=Adam(lr=0.3), eval_every=2, patience=100, seed=3, quiet=True)
    whole, _ = fit_weights(T.W0, T._loss, T._batch, T._val, steps=6, **kw)
    fit_weights(T.W0, T._loss, T._batch, T._val, steps=4, checkpoint=ck, **kw)
    resumed, _ = fit_weights(T.W0, T._loss, T._batch, T._val, steps=6, checkpoint=ck,
                             resume=True, **kw)
    out["resume_identical"] = bool((resumed["w"] == whole["w"]).all())
    try:  # 6 examples over 4 devices
        fit_weights(T.W0, T._loss, lambda rng: [a[:6] for a in T._batch(rng)], T._val, steps=1,
                    quiet=True)
        out["odd_batch"] = "accepted"
    except ValueError as e:
        out["odd_batch"] = str(e)
    out["mesh_of_2"] = mesh_of(2).size if out["devices"] > 1 else None
    print(json.dumps(out))
""")


def _sharded_runs(*devices: int) -> list[dict]:
    """SHARDED's output in one process per device count (at once: XLA_FLAGS must be set before
    jax is imported)."""
    script = SHARDED.format(tests=os.path.dirname(__file__))
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True,
                              env=dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=(
                                  f"--xla_force_host_platform_device_count={n}")))
             for n in devices]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
        outs.append(json.loads(out.strip().splitlines()[-1]))
    return outs


def test_four_devices_train_like_one():
    """Data-parallel training on 4 virtual CPU devices: the batch is split 4 ways, the model
    and weights replicated, and the loss history is one device's up to float32 summation order
    (measured: within 2e-6 relative; the L-BFGS tail at 1e-10 is rounding, hence the atol);
    a resumed 4-device run reaches the uninterrupted one's weights exactly."""
    one, four = _sharded_runs(1, 4)
    assert one["devices"] == 1 and four["devices"] == 4
    for key, atol in [("adam", 0.0), ("lbfgs", 1e-9)]:
        for part in ("val", "train"):
            np.testing.assert_allclose(four[key][part], one[key][part], rtol=1e-5, atol=atol)
        assert four[key]["returned_on"] == 1
    assert four["adam"]["val"][-1] < 0.5 * four["adam"]["val"][0]  # it trains
    assert four["seen"] == dict(batch_devices=4, split=True,
                                model_replicated=True, weights_devices=4,
                                weights_replicated=True)
    assert one["seen"]["batch_devices"] == 1
    assert "6 examples" in four["odd_batch"] and "4 devices" in four["odd_batch"]
    assert one["odd_batch"] == "accepted" and four["mesh_of_2"] == 2
    assert four["resume_identical"] and one["resume_identical"]


def test_device_choices_on_one_device():
    """devices=None, 1 and the default are the one-device loop (the same weights); a device
    count this process lacks, or an unknown name, is refused by name."""
    import jax
    kw = dict(optimizer=Adam(lr=0.3), steps=3, eval_every=3, seed=1, quiet=True)
    runs = [fit_weights(W0, _loss, _batch, _val, devices=d, **kw)[0]["w"]
            for d in ("local", None, 1, jax.local_devices()[:1])]
    for w in runs[1:]:
        np.testing.assert_array_equal(np.asarray(w), np.asarray(runs[0]))
    n = jax.local_device_count()
    with pytest.raises(ValueError, match=f"has {n} local device"):
        fit_weights(W0, _loss, _batch, _val, devices=n + 1, **kw)
    with pytest.raises(ValueError, match="expected 'local'"):
        fit_weights(W0, _loss, _batch, _val, devices="gpu", **kw)


def test_a_training_command_line_saves_its_command_and_history_and_removes_the_checkpoint(
        tmp_path, capsys):
    import argparse

    from jaxdenoise import registry
    from jaxdenoise.classical import Gaussian
    from jaxdenoise.training import History
    from jaxdenoise.training_cli import add_options, checkpoint_path, save_trained, train_kwargs

    p = argparse.ArgumentParser()
    add_options(p, "out steps minutes batch crop margin lr eval_every patience resume seed quiet",
                out=str(tmp_path / "m.jdn"), minutes=5.0)
    a = p.parse_args(["--crop", "16", "--resume"])
    kw = train_kwargs(a)
    assert (kw["size"], kw["minutes"], kw["resume"], "devices" in kw) == (16, 5.0, True, False)
    assert kw["checkpoint"] == str(tmp_path / "m.ckpt.jdn") == checkpoint_path(a.out)
    with pytest.raises(ValueError, match="out"):
        add_options(argparse.ArgumentParser(), "out")   # no usual default: one must be given
    with pytest.raises(ValueError, match="crop"):
        add_options(argparse.ArgumentParser(), "steps", crop=8)

    open(kw["checkpoint"], "wb").close()
    hist = History(step=[0, 2], val=[0.5, 0.25], train=[0.4], best_step=2, steps=2, seconds=1.23)
    save_trained(a.out, Gaussian(), hist, prog="python -m x", argv=["--crop", "16"],
                 data={"train_pairs": 3}, extra={"init": {}})
    assert not os.path.exists(kw["checkpoint"])
    _, meta = registry.load_file(a.out)
    assert list(meta) == ["command", "train_pairs", "steps_run", "best_step",
                          "val_relmse_initial", "val_relmse_best", "train_seconds", "history",
                          "init"]
    assert meta["command"] == "python -m x --crop 16"
    assert (meta["val_relmse_initial"], meta["val_relmse_best"]) == (0.5, 0.25)
    assert meta["history"]["val"] == [0.5, 0.25] and meta["train_seconds"] == 1.2
    assert "history" not in json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("module", ["jaxdenoise.kpcn.train", "jaxdenoise.rae.train",
                                    "jaxdenoise.layer_embedding.train"])
def test_a_cache_without_the_requested_scenes_stops_the_run(module, tmp_path):
    """A tracer change re-keys the render caches: no training may quietly go on without its
    scenes (each command against an empty cache)."""
    import importlib

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit, match=r"none of the 2 training scenes is cached under"):
        main(["--scenes", "4-5", "--val-scenes", "6", "--cache", str(tmp_path),
              "--out", str(tmp_path / "m.jdn"), "--quiet"])


def test_check_scenes_counts_the_procedural_scenes(capsys):
    from types import SimpleNamespace as Named

    from jaxdenoise.training_cli import check_scenes

    # a folder of files whose name starts with "proc" is not a procedural scene
    names = ("proc4/1spp", "proc4/4spp", "proc6/1spp", "mitsuba/room/4spp", "procyon/room/4spp")
    items = [Named(name=n) for n in names]
    check_scenes([4, 5, 6], items, "c/", "jaxdenoise.kpcn.data")
    assert "2 of 3 training scenes are cached" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="none of the 3 training scenes is cached under c/"):
        check_scenes([4, 5, 6], items[3:], "c/", "jaxdenoise.kpcn.data")
    check_scenes([], items[3:], "c/", "jaxdenoise.kpcn.data")  # files only: nothing asked
