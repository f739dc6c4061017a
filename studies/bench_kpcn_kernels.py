"""Speed of KPCN's kernel application and of filter inference on the CPU kernels.

    python -m studies.bench_kpcn_kernels [--size 512] [--repeats 5]

Three comparisons, each pair timed in turn (``bench_filters.alternated``: medians of
``--repeats`` runs after a warm-up, compile time apart) on one synthetic frame
(``bench_filters.scene``):

- ``kpcn3``: ``kpcn.apply.apply_kernels``, one image, 3 levels of 5x5 guided kernels, on the
  fused kernels against the XLA path (``JAXDENOISE_KERNELS=0``), forward and gradient (w.r.t.
  image, logits and bandwidths);
- ``atrous`` / ``jbf``: inference of the classical denoisers (``classical.ATrous()``,
  ``classical.JointBilateral()``, ``d(frame).color``) with the weighted sums' primal on the
  kernels against the primal traced inside ``filters.core.xla_primal()`` (the XLA primal every
  undifferentiated call ran before);
- ``kpcn_model``: the shipped KPCN (``registry.load("kpcn")``) likewise.

Writes studies/results/kpcn_kernel_speed.md (the figures as a table; the commentary lives in
the file's own notes below the table, kept on rewrite).
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from jaxdenoise import classical, kernels, registry
from jaxdenoise.filters.core import xla_primal
from jaxdenoise.frame import Frame
from jaxdenoise.io import atomic_write_text
from jaxdenoise.kpcn import apply as A
from jaxdenoise.xla import jit

from .bench_filters import RESULTS, alternated, compiled, on_path, scene

OUT = RESULTS / "kpcn_kernel_speed.md"
NOTES = "## Notes"


def _kpcn_inputs(size, seed=0):
    rng = np.random.default_rng(seed)
    z = A.bound_logits(jnp.asarray(4.0 * rng.normal(size=(3, 25, size, size)), jnp.float32))
    bw = jnp.asarray(2.0 * rng.random((3, len(A.GUIDES), size, size)), jnp.float32)
    return z, bw


def _pair(out, name, first, second, args, repeats, labels):
    """Compile both (contexts ``first``/``second``: (context, fn)), time them in turn. Each
    is traced through a fresh wrapper: jit caches traces per function, and the paths are
    chosen at trace time."""
    calls = []
    for (ctx, fn), label in zip((first, second), labels):
        with ctx:
            c, _, comp = compiled(jit(lambda *a, fn=fn: fn(*a)), args)
        out[f"{name}_{label}_compile_s"] = c
        calls.append(lambda comp=comp: comp(*args))
    times = alternated(calls, repeats)
    for t, label in zip(times, labels):
        out[f"{name}_{label}_s"] = t
    out[f"{name}_{labels[1]}_over_{labels[0]}"] = times[1] / times[0]


def run(size=512, repeats=5):
    out = {"size": size, "repeats": repeats, "cpu_count": os.cpu_count(),
           "jax_version": jax.__version__, "kernel_path": kernels.kernel_path(),
           "load_1min_start": os.getloadavg()[0]}
    color, guides, _ = scene(size)
    z, bw = _kpcn_inputs(size)
    g = {"normal": guides["normal"], "depth": jnp.log(guides["depth"])}
    labs = ("fwd", "fwd_xla")

    def kpcn(x, z, bw):
        return A.apply_kernels(x, z, 5, bandwidths=bw, guides=g)

    def kpcn_grad(x, z, bw):
        return jax.grad(lambda *a: jnp.sum(jnp.sin(kpcn(*a))), argnums=(0, 1, 2))(x, z, bw)

    _pair(out, "kpcn3", (on_path(True), kpcn), (on_path(False), kpcn), (color, z, bw), repeats,
          labs)
    _pair(out, "kpcn3_grad", (on_path(True), kpcn_grad), (on_path(False), kpcn_grad),
          (color, z, bw), repeats, ("kernel", "xla"))
    out["kpcn3_fwd_taps_per_s"] = 3 * 25 * size * size / out["kpcn3_fwd_s"]
    out["kpcn3_fwd_xla_taps_per_s"] = 3 * 25 * size * size / out["kpcn3_fwd_xla_s"]

    frame = Frame(color, albedo=np.full_like(color, 0.5), normal=guides["normal"],
                  depth=guides["depth"], variance=np.full(color.shape[:2] + (1,), 0.01,
                                                          np.float32))
    denoisers = [("atrous", classical.ATrous()), ("jbf", classical.JointBilateral()),
                 ("kpcn_model", registry.load("kpcn"))]
    for name, d in denoisers:
        fn = lambda d, f: d(f).color
        _pair(out, name, (on_path(True), fn), (xla_primal(), fn), (d, frame), repeats,
              ("kernel_primal", "xla_primal"))
    out["load_1min_end"] = os.getloadavg()[0]
    return out


def report(out, command):
    old = OUT.read_text() if OUT.exists() else ""
    notes = old[old.index(NOTES):] if NOTES in old else f"{NOTES}\n"
    lines = ["# KPCN's kernel application and filter inference on the CPU kernels", "",
             f"`{command}`: {out['size']}x{out['size']}, {out['cpu_count']} CPUs, jax "
             f"{out['jax_version']}, weighted sums on `{out['kernel_path']}`; medians of "
             f"{out['repeats']} runs after warm-up, each pair timed in turn, compile time "
             f"apart; 1-minute load {out['load_1min_start']:.1f} at the start, "
             f"{out['load_1min_end']:.1f} at the end.", "", "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
              for k, v in out.items()]
    return "\n".join(lines) + "\n\n" + notes


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    out = run(args.size, args.repeats)
    command = " ".join(["python -m studies.bench_kpcn_kernels"]
                       + list(sys.argv[1:] if argv is None else argv))
    text = report(out, command)
    print(text)
    RESULTS.mkdir(exist_ok=True)
    atomic_write_text(OUT, text)


if __name__ == "__main__":
    main()
