"""Benchmark of jaxdenoise.filters against OpenCV's joint bilateral filter, in the same run.

    python -m studies.bench_filters [--quick] [--json FILE] [--repeats N]

Both paths of the weighted sum are measured in turn: the default one (the fused CPU kernels,
``jaxdenoise/kernels``, when they are built: ``kernel_path``) under the unprefixed keys, and
the XLA path (``JAXDENOISE_KERNELS=0``) under ``*_xla_*`` keys, with ``*_ffi_over_xla`` the
forward speed-up. ``*_gflops`` counts the kernel's floating-point operations per tap
(``FLOPS_PER_TAP``, from its formulas) times the taps, and ``*_peak_fraction`` divides that
rate by the machine's measured peak (``peak_gflops``: a float32 matrix product in numpy's BLAS,
measured in the same run).

For 512x512 and 1024x1024 (``--quick``: 512x512, radii 2 and 10): forward and
forward+backward megapixels per second (medians of ``--repeats`` runs after a warm-up, the
forward pass, the gradient and OpenCV timed in turn so that load drift hits all alike; compile
time reported separately) and peak memory of ``joint_bilateral`` (colour + normal + depth
guides) at radius 2, 5 and 10 and of ``atrous`` / ``svgf_spatial`` with 5 levels, against
``cv2.ximgproc.jointBilateralFilter`` at d = 2r + 1 with a 3-channel guide. The joint bilateral
is measured on the square (2r+1)^2 window (the library's default, ``jbf_r*``) and on the disc
dy^2 + dx^2 <= r^2 (``jbf_disc_r*``), which is the footprint OpenCV filters over (13 taps at
r = 2 against the square's 25; opencv_contrib, modules/ximgproc/src/joint_bilateral_filter.cpp).

Peak memory: the compiler's buffer assignment for one call (XLA's memory analysis: temporaries
+ arguments + outputs, ``*_xla_mib``), which is what a call needs at its peak; the targets use
it. Next to it, ``*_peak_mib`` is the rise of the process's resident-set high-water mark
(VmHWM, reset through /proc/self/clear_refs) over the resident set before one call after
warm-up. That rise under-reads small footprints, since the allocator reuses pages it already
holds: with the banded filters it read 6 MiB for an r2 gradient whose arguments and outputs
alone take 10 MiB.

XLA_FLAGS: unless ``--no-vector-flag`` (or XLA_FLAGS already set), this script sets
``--xla_cpu_prefer_vector_width=512`` before importing JAX: it made these compute-bound
filters faster on the benchmark machine (``studies/results/bench_filters.md``). The library
itself never sets it.

Allocator: unless ``--default-allocator``, the script first calls
``jaxdenoise.memory.retain_freed_memory`` as the ``jaxdenoise`` command line does, so that
XLA's buffers freed after one call are reused by the next instead of being faulted in afresh
(``studies/results/bench_filters_quick_default_allocator.md`` is a run without it). OpenCV
runs in the same process under the same setting.
Writes studies/results/bench_filters.md (``--quick``: bench_filters_quick.md) and ``--json``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import sys
import time
from pathlib import Path

VECTOR_FLAG = "--xla_cpu_prefer_vector_width=512"


def _set_flags(argv):
    if "--no-vector-flag" not in argv and "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = VECTOR_FLAG


if __name__ == "__main__":  # imported (studies.fusion_probe, tests), it leaves XLA_FLAGS alone
    _set_flags(sys.argv)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxdenoise import filters as F  # noqa: E402
from jaxdenoise import kernels  # noqa: E402
from jaxdenoise.io import atomic_write_text  # noqa: E402
from jaxdenoise.memory import retain_freed_memory  # noqa: E402
from jaxdenoise.progress import Progress  # noqa: E402
from jaxdenoise.xla import COMPILER_OPTIONS, jit  # noqa: E402

RESULTS = Path(__file__).parent / "results"
JBF_PARAMS = {"sigma_s": 3.0, "sigma_color": 0.3, "sigma_n": 32.0, "sigma_depth": 0.05}
JBF_FACTORS = ("spatial", "color", "normal", "depth")
# The tap loop: None is the library default (unrolled up to core.UNROLL_MAX_TAPS taps, rows
# in a lax.scan beyond); ``--tap-loop scan`` / ``unrolled`` force one on the joint bilateral.
SCAN = None
JIT = jit  # jaxdenoise.xla.jit; ``--default-emitters`` measures plain jax.jit


def scene(size, seed=0):
    """A synthetic noisy frame: smooth shapes, normals, depth with edges, noise, (H, W, C)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / size
    clean = np.stack([0.5 + 0.4 * np.sin(6 * xx), 0.5 + 0.4 * np.cos(5 * yy),
                      0.5 + 0.3 * np.sin(4 * (xx + yy))], -1)
    disc = (xx - 0.5) ** 2 + (yy - 0.5) ** 2 < 0.1
    clean[disc] *= 0.4
    color = clean + 0.1 * rng.normal(size=clean.shape)
    n = np.stack([np.where(disc, 0.3, 0.0) + 0 * xx, 0 * xx, np.ones_like(xx)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    depth = (2.0 + xx + np.where(disc, -0.5, 0.0))[..., None]
    var = np.full(depth.shape, 0.01)
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)
    return f32(color), {"normal": f32(n), "depth": f32(depth)}, f32(var)


# Floating-point operations per tap and pixel in the fused kernel (jaxdenoise/kernels/fused.h),
# counting a fused multiply-add as two: the factors' log-weights (spatial 2; colour distance
# over 3 channels 7; normal power: 3-channel dot 6, clip 2, log 16, scale 1; depth plane 7;
# SVGF luminance 3; SVGF depth 8; the tap's static log-weight 1), the exp (15) and the sums
# (weight 1, 3 channels 6, squared-weight variance 3).
FLOPS_PER_TAP = {
    "jbf": 2 + 7 + 25 + 7 + 15 + 7,
    "atrous5": 1 + 7 + 25 + 7 + 15 + 7,
    "svgf5": 1 + 3 + 25 + 8 + 15 + 7 + 3,
}


def cpu_model() -> str:
    """The CPU's model name and its widest vector extension (the kernels are built for the
    machine they run on, so the same code runs at other rates on AVX2 and AVX-512 hosts)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "unknown"
    name = re.search(r"model name\s*:\s*(.*)", info)
    flags = set((re.search(r"flags\s*:\s*(.*)", info) or re.search("", "")).group(0).split())
    isa = next((f for f in ("avx512f", "avx2", "sse4_2") if f in flags), "other")
    return f"{name.group(1).strip() if name else 'unknown'} ({isa})"


def peak_gflops(n=1024, repeats=5):
    """The machine's measured float32 peak: GFLOP/s of an n x n matrix product in numpy's
    BLAS (all cores), the best of ``repeats``."""
    a = np.random.default_rng(0).random((n, n), dtype=np.float32)
    a @ a
    best = min(_timed(lambda: a @ a) for _ in range(repeats))
    return 2 * n ** 3 / best / 1e9


def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


class on_path:
    """Context: trace with the kernels (``kernel=True``, the default path) or on the XLA path
    (``JAXDENOISE_KERNELS=0``, read at trace time)."""

    def __init__(self, kernel):
        self.kernel = kernel

    def __enter__(self):
        self.saved = os.environ.get(kernels.ENV_DISABLE)
        os.environ[kernels.ENV_DISABLE] = "1" if self.kernel else "0"

    def __exit__(self, *exc):
        if self.saved is None:
            os.environ.pop(kernels.ENV_DISABLE, None)
        else:
            os.environ[kernels.ENV_DISABLE] = self.saved


def _rss_kib(field):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def peak_mib(fn, *args):
    """Rise of the resident high-water mark over the current resident set during fn(*args)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        return float("nan")
    base = _rss_kib("VmRSS")
    jax.block_until_ready(fn(*args))
    return (_rss_kib("VmHWM") - base) / 1024.0


def compiled(fn, args):
    """(compile seconds, XLA's memory estimate in MiB, the compiled function, warmed up)."""
    t = time.perf_counter()
    comp = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t
    mem = comp.memory_analysis()
    xla_mib = float("nan")
    if mem is not None:
        xla_mib = (mem.temp_size_in_bytes + mem.argument_size_in_bytes
                   + mem.output_size_in_bytes) / 2 ** 20
    jax.block_until_ready(comp(*args))  # warm-up
    return compile_s, xla_mib, comp


def alternated(calls, repeats):
    """Median seconds of each zero-argument call, the calls timed in turn ``repeats`` times, so
    that a change in the machine's load between them hits all of them alike."""
    runs = [[] for _ in calls]
    for _ in range(repeats):
        for i, call in enumerate(calls):
            t = time.perf_counter()
            jax.block_until_ready(call())
            runs[i].append(time.perf_counter() - t)
    return [statistics.median(r) for r in runs]


def _loss_grad(filter_fn):
    """jit(grad) of a weighted sum of the output w.r.t. (params, image): a full backward pass."""
    def loss(params, x, *rest):
        out = filter_fn(x, params, *rest)
        out = out[0] if isinstance(out, tuple) else out
        return jnp.sum(out * jnp.array([0.3, 0.5, 0.2]))
    return JIT(jax.grad(loss, argnums=(0, 1)))


def opencv_jbf(radius, color, guide):
    """OpenCV's joint bilateral at the same radius and sigmas (a zero-argument call), or None
    without opencv-contrib."""
    try:
        import cv2
        cv2.ximgproc  # noqa: B018
    except (ImportError, AttributeError):
        return None
    cv2.setNumThreads(os.cpu_count() or 1)
    d = 2 * radius + 1
    call = lambda: cv2.ximgproc.jointBilateralFilter(guide, color, d, JBF_PARAMS["sigma_color"],
                                                     JBF_PARAMS["sigma_s"])
    call()
    return call


def bench_config(name, size, filter_fn, args, repeats, out, peer=None, taps=None, flops=None):
    """Forward and forward+backward of filter_fn(x, params, *rest) -> image on the default path
    and (when the kernels run) on the XLA path, timed in turn with ``peer`` (a zero-argument
    call, e.g. OpenCV), whose MP/s goes to ``out[peer_key]``. ``taps`` (per pixel) and
    ``flops`` (per tap) give the kernel's GFLOP/s and its fraction of ``out['peak_gflops']``."""
    mp = size * size / 1e6
    gargs = (args[1], args[0]) + tuple(args[2:])
    paths = [("", True)] + ([("xla_", False)] if out["kernel_path"] == "ffi" else [])
    calls = []
    for prefix, kernel in paths:
        key = f"{name}_{size}_{prefix}"
        with on_path(kernel):  # fresh wrappers: traces are cached per function
            c, xla, fwd = compiled(JIT(lambda *a: filter_fn(*a)), args)
            out[f"{key}fwd_compile_s"] = c
            if not prefix:
                out[f"{key}fwd_peak_mib"] = peak_mib(fwd, *args)
                out[f"{key}fwd_xla_mib"] = xla
            c, xla, grad = compiled(_loss_grad(lambda *a: filter_fn(*a)), gargs)
            out[f"{key}grad_compile_s"] = c
            if not prefix:
                out[f"{key}grad_peak_mib"] = peak_mib(grad, *gargs)
                out[f"{key}grad_xla_mib"] = xla
                out[f"{key}grad_over_fwd_mem"] = xla / out[f"{key}fwd_xla_mib"]
        calls += [lambda fwd=fwd: fwd(*args), lambda grad=grad: grad(*gargs)]
    if peer and peer[1]:
        calls.append(peer[1])
    times = alternated(calls, repeats)
    for i, (prefix, _) in enumerate(paths):
        key = f"{name}_{size}_{prefix}"
        out[f"{key}fwd_mps"] = mp / times[2 * i]
        out[f"{key}grad_mps"] = mp / times[2 * i + 1]
        out[f"{key}grad_over_fwd"] = times[2 * i + 1] / times[2 * i]
    if len(paths) > 1:
        out[f"{name}_{size}_ffi_over_xla"] = times[2] / times[0]
        out[f"{name}_{size}_ffi_over_xla_grad"] = times[3] / times[1]
    if taps and flops:
        gflops = size * size * taps * flops / times[0] / 1e9
        out[f"{name}_{size}_gflops"] = gflops
        out[f"{name}_{size}_peak_fraction"] = gflops / out["peak_gflops"]
    if peer:
        out[peer[0]] = mp / times[-1] if peer[1] else float("nan")


def run(quick=False, repeats=3, sizes=None, radii=None, kinds=("jbf", "disc", "atrous", "svgf"),
        partial=None):
    """Every figure in one flat dict; ``partial``: a path rewritten after each configuration
    (so that a long run interrupted still leaves what it measured)."""
    sizes = sizes or ((512,) if quick else (512, 1024))
    radii = radii or ((2, 10) if quick else (2, 5, 10))
    out = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "cpu_count": os.cpu_count(),
           "cpu": cpu_model(), "jax_version": jax.__version__, "repeats": repeats,
           "load_1min_start": os.getloadavg()[0], "kernel_path": kernels.kernel_path(),
           "peak_gflops": peak_gflops()}
    params = {k: jnp.float32(v) for k, v in JBF_PARAMS.items()}
    configs = [(s, (window, r)) for s in sizes for r in radii
               for window, kind in (("square", "jbf"), ("disc", "disc")) if kind in kinds] + \
              [(s, w) for w in ("atrous", "svgf") if w in kinds for s in sizes]
    with Progress(len(configs), "bench_filters") as bar:
        for size, what in configs:
            color, guides, var = scene(size)
            if isinstance(what, tuple):
                # the square (2r+1)^2 window (the library's default) and the disc, OpenCV's own
                # footprint; OpenCV is timed in turn with each
                window, r = what
                name = f"jbf_r{r}" if window == "square" else f"jbf_disc_r{r}"
                fn = lambda x, p, g, r=r, window=window: F.joint_bilateral(
                    x, g, p, radius=r, window=window, factors=JBF_FACTORS, scan=SCAN)
                peer_key = f"opencv_{name}_{size}_mps"
                peer = (peer_key, opencv_jbf(r, color, np.ascontiguousarray(guides["normal"])))
                taps = len(F.dense_taps(r, window=window))
                bench_config(name, size, fn, (color, params, guides), repeats, out, peer,
                             taps, FLOPS_PER_TAP["jbf"])
                out[f"{name}_{size}_over_opencv"] = (out[f"{name}_{size}_fwd_mps"]
                                                     / out[peer_key])
            elif what == "atrous":
                ap = {"sigma_color": F.atrous_schedule(0.6), "sigma_n": jnp.float32(32.0),
                      "sigma_depth": jnp.float32(0.05)}
                fn = lambda x, p, g: F.atrous(x, g, p, levels=5, scan=SCAN is not False,
                                              factors=("color", "normal", "depth"))
                bench_config("atrous5", size, fn, (color, ap, guides), repeats, out,
                             taps=5 * 24, flops=FLOPS_PER_TAP["atrous5"])
            else:
                sp = {k: jnp.float32(v) for k, v in F.SVGF_DEFAULTS.items()}
                fn = lambda x, p, v, g: F.svgf_spatial(x, v, g, p, levels=5,
                                                       scan=SCAN is not False)
                bench_config("svgf5", size, fn, (color, sp, var, guides), repeats, out,
                             taps=5 * 24, flops=FLOPS_PER_TAP["svgf5"])
            bar.update(1, config=f"{what}@{size}")
            if partial:
                atomic_write_text(partial, json.dumps(out, indent=1, sort_keys=True))
    for s in sizes if {2, 10} <= set(radii) and "jbf" in kinds else ():
        out[f"jbf_r10_over_r2_{s}_grad_peak"] = (out[f"jbf_r10_{s}_grad_xla_mib"]
                                                 / out[f"jbf_r2_{s}_grad_xla_mib"])
        out[f"jbf_r10_over_r2_{s}_grad_rss"] = (out[f"jbf_r10_{s}_grad_peak_mib"]
                                                / out[f"jbf_r2_{s}_grad_peak_mib"])
    return out


TARGETS = [  # the fused kernels' targets
    ("atrous5_512_fwd_mps", ">=", 12.0, "a-trous 5 levels, MP/s"),
    ("svgf5_512_fwd_mps", ">=", 10.0, "SVGF spatial 5 levels, MP/s"),
    ("jbf_r2_512_over_opencv", ">=", 1.5, "joint bilateral r2 (square) vs OpenCV"),
    ("jbf_r10_512_over_opencv", ">=", 1.5, "joint bilateral r10 (square) vs OpenCV"),
    ("jbf_disc_r2_512_over_opencv", ">=", 1.5, "joint bilateral r2, both on the disc"),
    ("jbf_disc_r10_512_over_opencv", ">=", 1.5, "joint bilateral r10, both on the disc"),
    ("jbf_r2_512_grad_over_fwd", "<=", 3.0, "fwd+bwd / fwd at r2"),
    ("jbf_r10_512_grad_over_fwd", "<=", 3.0, "fwd+bwd / fwd at r10"),
    ("atrous5_512_grad_over_fwd", "<=", 3.0, "fwd+bwd / fwd, a-trous"),
    ("svgf5_512_grad_over_fwd", "<=", 3.0, "fwd+bwd / fwd, SVGF"),
    ("jbf_r10_over_r2_512_grad_peak", "<=", 3.0, "grad peak memory r10 / r2 (XLA)"),
]


def report(out):
    lines = ["# bench_filters", "", f"`{out.get('command', 'python -m studies.bench_filters')}` — XLA_FLAGS="
             f"`{out['xla_flags']}`, {out['cpu_count']} CPUs ({out.get('cpu', 'unknown')}), jax {out['jax_version']}, "
             f"median of {out['repeats']} runs after warm-up (forward, gradient and OpenCV timed in "
             f"turn); weighted sums on `{out.get('kernel_path')}`, measured peak "
             f"{out.get('peak_gflops', float('nan')):.0f} GFLOP/s (float32 sgemm); tap loop "
             f"{out.get('tap_loop', 'auto')}; allocator {out.get('allocator', 'glibc default')}; "
             f"1-minute load "
             f"{out.get('load_1min_start', float('nan')):.1f} at the start, "
             f"{out.get('load_1min_end', float('nan')):.1f} at the end.", "",
             "| figure | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |"
              for k, v in out.items()]
    lines += ["", "## Targets", "", "| target | value | goal | met |", "|---|---|---|---|"]
    for key, op, goal, label in TARGETS:
        v = out.get(key, float("nan"))
        if v != v:
            continue
        met = (v >= goal) if op == ">=" else (v <= goal)
        lines.append(f"| {label} (`{key}`) | {v:.3g} | {op} {goal} | {'yes' if met else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="512x512 only, radii 2 and 10")
    ap.add_argument("--json", metavar="FILE", help="write every figure as one flat JSON object")
    ap.add_argument("--repeats", type=int, default=None, help="timed runs per figure")
    ap.add_argument("--tap-loop", choices=("auto", "scan", "unrolled"), default="auto",
                    help="auto: the library default (small stencils unrolled, large ones in a "
                         "scan); scan / unrolled: force one on the joint bilateral (unrolled: "
                         "also unrolls the a-trous levels)")
    ap.add_argument("--default-emitters", action="store_true",
                    help=f"plain jax.jit instead of jaxdenoise.xla.jit ({COMPILER_OPTIONS})")
    ap.add_argument("--sizes", type=int, nargs="+", help="override the image sizes")
    ap.add_argument("--radii", type=int, nargs="+", help="override the joint bilateral radii")
    ap.add_argument("--only", nargs="+", choices=("jbf", "disc", "atrous", "svgf"),
                    default=("jbf", "disc", "atrous", "svgf"),
                    help="which filters to measure (jbf: the square window; disc: the joint "
                         "bilateral on OpenCV's disc footprint)")
    ap.add_argument("--no-vector-flag", action="store_true",
                    help=f"do not set XLA_FLAGS={VECTOR_FLAG} (must be decided before JAX loads)")
    ap.add_argument("--default-allocator", action="store_true",
                    help="leave glibc's allocator as it is instead of "
                         "jaxdenoise.memory.retain_freed_memory (what the command line sets)")
    args = ap.parse_args(argv)
    retained = not args.default_allocator and retain_freed_memory()
    global SCAN, JIT
    SCAN = {"auto": None, "scan": True, "unrolled": False}[args.tap_loop]
    JIT = jax.jit if args.default_emitters else jit
    out = run(quick=args.quick, repeats=args.repeats or (2 if args.quick else 3),
              sizes=args.sizes, radii=args.radii, kinds=tuple(args.only), partial=args.json)
    out["tap_loop"] = args.tap_loop
    out["allocator"] = "retain_freed_memory" if retained else "glibc default"
    out["command"] = " ".join(["python -m studies.bench_filters"]
                              + list(sys.argv[1:] if argv is None else argv))
    out["load_1min_end"] = os.getloadavg()[0]
    out["compiler_options"] = "default" if JIT is jax.jit else str(COMPILER_OPTIONS)
    text = report(out)
    print(text)
    RESULTS.mkdir(exist_ok=True)
    atomic_write_text(RESULTS / ("bench_filters_quick.md" if args.quick else "bench_filters.md"),
                      text)
    if args.json:
        atomic_write_text(args.json, json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
