"""Rendering a frame: pixel blocks on 2 parallel pipelines, per-pixel statistics, the Render.

The image is cut into blocks of pixels; a pipeline claims the next unclaimed block (so a
pipeline slowed by other jobs on the machine takes fewer) and traces all its samples, in
batches of about 32K paths (the block's pixels times a run of sample indices), in sample order,
into the block's own rows of the per-pixel statistics. A pixel's statistics are thus made by one
pipeline in one order, and the result depends neither on timing nor on the pipeline count.
Pipeline 0 runs in the calling process and the others in forked child processes that write
into the statistics in shared memory: threads would share one GIL, and numpy's per-call
overhead holds it so much that two threads ran no faster than one (cornell 256x256, 8K- to
256K-path batches; two processes keep a core each). Without ``os.fork`` they are threads.
"""

from __future__ import annotations

import dataclasses
import mmap
import multiprocessing
import os
import signal
import time
import traceback
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from jaxdenoise.frame import CHANNELS, Frame
from jaxdenoise.progress import Progress

from .heap import keep_freed_memory
from .integrator import MISS_DEPTH, PATH_CHANNELS, trace
from .light_select import REC709_Y
from .rng import frame_seed, path_keys
from .many_lights import STRATEGIES as LIGHT_STRATEGIES
from .many_lights import first_vertex_direct, new_restir, uniform_lights
from .gi_paths import GI_MODES, first_vertex_gi
from .restir_gi import new_restir_gi
from .scene import Scene
from .scenes import get_scene, scene_names

# 32K paths: fewer numpy calls per path than 8K, arrays still in a core's L2 cache (one
# pipeline's CPU per sample: cornell 0.95x, whiteroom 0.88x of 8K; 64K: 0.96x, 1.03x)
BATCH_PATHS = 1 << 15
SAMPLES_PER_BATCH = 16  # a batch holds up to 16 samples of each of its pixels: fewer merges
BLOCKS_PER_PIPELINE = 4  # at least this many blocks per pipeline where batches stay full
MAX_SPP = 1 << 20
_Y32 = REC709_Y.astype(np.float32)
MAX_PIXELS = 1 << 24


@dataclasses.dataclass
class Render:
    """A rendered frame: ``frame`` (Frame of float32 HWC arrays, objectid uint32), ``header``
    (EXR attributes) and ``stats`` (timings: seconds, embree_seconds, samples_per_s);
    ``jitter``: the camera's sub-pixel offset (jx, jy) in pixels, (0, 0) when off: pixel (i, j)
    covers [i + jx, i + 1 + jx) x [j + jy, j + 1 + jy) of the un-jittered image."""

    frame: Frame
    header: dict
    stats: dict
    jitter: tuple[float, float] = (0.0, 0.0)

    def channels(self) -> dict[str, np.ndarray]:
        """EXR channel name (DESIGN.md) -> (H, W) array."""
        out = {}
        for field, names in CHANNELS.items():
            buf = getattr(self.frame, field)
            if buf is not None:
                for i, name in enumerate(names):
                    out[name] = buf[..., i]
        return out

    def write(self, path) -> None:
        from jaxdenoise.io import write_exr

        write_exr(path, self.channels(), self.header)


class _Stats:
    """Per-pixel accumulators of one pipeline: float64 sums of the averaged AOVs and, for the
    three luminances, count / mean / M2 merged batch by batch with Chan, Golub and LeVeque's
    pairwise update (the parallel form of Welford's algorithm; "Algorithms for computing the
    sample variance", 1983, eq. 2.1). All of them are rows of one (21, npix) float64 block,
    in anonymous shared memory when ``shared``, so that a forked pipeline's writes are seen by
    its parent (counts are whole numbers, exact in float64)."""

    def __init__(self, npix: int, shared: bool = False, buffer=None, fresh: bool = True):
        if buffer is not None:  # a pipeline pool's shared block, zeroed here when ``fresh``
            buf = np.frombuffer(buffer, np.float64, 21 * npix).reshape(21, npix)
            if fresh:
                buf[:] = 0
        elif shared:
            buf = np.frombuffer(mmap.mmap(-1, 21 * npix * 8), np.float64).reshape(21, npix)
        else:
            buf = np.zeros((21, npix))
        self.sums = buf[0:14]  # the rows of PATH_CHANNELS
        self.mean = buf[14:17]  # luminance of colour, direct, indirect
        self.m2 = buf[17:20]
        self.n = buf[20]

    def add(self, p0: int, count: int, m: int, batch) -> None:
        """Add a PathBatch of m samples of pixels p0 .. p0 + count - 1 (sample-major)."""
        sl = slice(p0, p0 + count)
        self.sums[:, sl] += batch.channels.reshape(14, m, count).sum(axis=1)
        y = np.empty((3, m, count), np.float32)  # float32 per sample; the merge is float64
        for rgb, row in ((batch.direct, y[1]), (batch.indirect, y[2])):
            np.multiply(rgb[0].reshape(m, count), _Y32[0], out=row)  # no BLAS in a forked child
            row += rgb[1].reshape(m, count) * _Y32[1]
            row += rgb[2].reshape(m, count) * _Y32[2]
        np.add(y[1], y[2], out=y[0])
        mb = y.mean(axis=1)
        self._merge(sl, m, mb, ((y - mb[:, None]) ** 2).sum(axis=1))

    def _merge(self, sl, nb, mb, m2b) -> None:
        na = float(self.n[sl.start])  # every pixel of a block has had the same samples
        if na == 0:  # the block's first batch: the update below reduces to a copy, bit for bit
            self.mean[:, sl], self.m2[:, sl] = mb, m2b
        else:
            n = na + nb
            delta = mb - self.mean[:, sl]
            self.mean[:, sl] += delta * (nb / n)
            delta *= delta
            delta *= na * nb / n
            delta += m2b
            self.m2[:, sl] += delta
        self.n[sl] = na + nb


@dataclasses.dataclass
class _Job:
    """What a render's pipelines need besides the scene (picklable, for ``tracer.Pipelines``):
    blocks as ``_blocks`` makes them; table: the Lights to sample (None: the scene's);
    direct0: (spp, npix, 3) first-vertex direct light of a many-light strategy, or None;
    indirect0: (spp, npix, 3) first-vertex indirect light of ReSTIR GI, or None."""

    camera: object
    stream: int
    width: int
    height: int
    spp: int
    max_depth: int
    rr_depth: int
    blocks: list
    n_batches: int
    table: object = None
    direct0: object = None
    indirect0: object = None


def _cpu_seconds(children: bool = False) -> float:
    """User + system CPU seconds of this process so far (all its threads), or of its awaited
    children."""
    if not children:
        return time.process_time()
    try:
        import resource  # POSIX; os.times counts in clock ticks (10 ms)
    except ImportError:
        return 0.0
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _shared_info(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(info (count, 2): per pipeline seconds inside Embree and batches done; claimed (1,): the
    next unclaimed block), float64 in anonymous shared memory, zero."""
    info = np.frombuffer(mmap.mmap(-1, 16 * count + 8), np.float64)
    return info[:-1].reshape(count, 2), info[-1:]


def _pipeline(k: int, sc: Scene, job: _Job, stats: "_Stats", info: np.ndarray,
              claimed: np.ndarray, lock, bar=None, prelude=None) -> None:
    """Pipeline k of a render: claim the next unclaimed block (under ``lock``) until none is
    left, trace its samples batch by batch in sample order into ``stats``; count Embree seconds
    and batches in info[k]; pipeline 0 moves the progress bar. ``prelude()``, if given, runs
    first: other work of the render that thus overlaps the other pipelines' tracing."""
    keep_freed_memory()  # numpy's temporaries reuse pages instead of faulting new ones
    if prelude is not None:
        prelude()

    def claim() -> int:
        with lock:
            j = int(claimed[0])
            claimed[0] = j + 1
        return j

    spp = job.spp
    while (j := claim()) < len(job.blocks):
        p0, count, per = job.blocks[j]
        pix = np.arange(p0, p0 + count)
        for s0 in range(0, spp, per):
            m = min(per, spp - s0)
            samples = np.arange(s0, s0 + m)
            keys = path_keys(job.stream, pix[None, :], samples[:, None]).ravel()  # sample-major
            res = trace(sc, job.camera, np.tile(pix, m), np.repeat(samples, count),
                        seed=job.stream, width=job.width, height=job.height,
                        max_depth=job.max_depth, rr_depth=job.rr_depth, lights=job.table,
                        direct0=None if job.direct0 is None
                        else job.direct0[s0:s0 + m, p0:p0 + count].reshape(-1, 3), keys=keys,
                        indirect0=None if job.indirect0 is None
                        else job.indirect0[s0:s0 + m, p0:p0 + count].reshape(-1, 3))
            stats.add(p0, count, m, res)
            info[k] += (res.embree_s, 1)
            if k == 0 and bar is not None:  # the children's progress is read from ``info``
                bar.update(info[:, 1].sum() - bar.done)


def _fork_per_render(sc: Scene, job: _Job, threads: int, bar, prelude=None):
    """Trace a render on ``threads`` pipelines forked for it (``_parallel``): (stats, info,
    CPU seconds of the children, which the caller's own CPU time does not count)."""
    threads = max(1, min(threads, len(job.blocks)))
    stats = _Stats(job.width * job.height, shared=threads > 1)
    info, claimed = _shared_info(threads)
    lock = multiprocessing.Lock()
    sc.embree(), sc.occluders(), sc.walls()  # BVHs built and committed before any fork
    before = _cpu_seconds(children=True)
    _parallel(lambda k: _pipeline(k, sc, job, stats, info, claimed, lock, bar,
                                  prelude if k == 0 else None), threads)
    return stats, info, _cpu_seconds(children=True) - before  # awaited children count


# The parent's ends of the pipes of every live ``tracer.Pipelines`` pool in this process. A
# forked child closes them all: holding a copy of a pool's job pipe, it would keep that pool's
# children from seeing the pipe close, and the pool's close() would wait for them forever.
POOL_PIPE_FDS: set[int] = set()


def _fork() -> int:
    """``os.fork()`` for a render pipeline: without the warnings that Python >= 3.12 and JAX
    give for a process with threads (the child needs none of them: numpy and Embree only, then
    ``os._exit``); the child closes ``POOL_PIPE_FDS``. Raises OSError where the fork fails."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.filterwarnings("ignore", r"os\.fork\(\) was called", RuntimeWarning)
        pid = os.fork()
    if pid == 0:
        for fd in POOL_PIPE_FDS:
            os.close(fd)
        POOL_PIPE_FDS.clear()
    return pid


def _parallel(work, count: int) -> None:
    """Run ``work(k)`` for k in 0 .. count - 1 at once: k = 0 here, the others in forked child
    processes (which share nothing with this one but what ``work`` writes to shared memory) or,
    without ``os.fork``, threads; a k whose fork fails (no memory for one) runs here after 0.
    A failure in a child is raised here with its traceback."""
    if count == 1 or not hasattr(os, "fork"):
        if count == 1:
            return work(0)
        with ThreadPoolExecutor(count) as pool:
            return list(pool.map(work, range(count)))
    children, here, ok = [], [0], False
    try:
        for k in range(1, count):
            r, w = os.pipe()
            try:
                pid = _fork()
            except OSError:
                os.close(r)
                os.close(w)
                here.append(k)
                continue
            if pid == 0:  # the child: numpy and Embree only, then exit without cleanup
                code = 1
                try:
                    os.close(r)
                    work(k)
                    code = 0
                except BaseException:  # noqa: BLE001  (reported to the parent, never raised)
                    os.write(w, traceback.format_exc().encode()[-60000:])
                finally:
                    os._exit(code)
            os.close(w)
            children.append((pid, r))
        for k in here:
            work(k)
        ok = True
    finally:  # on an error here (or Ctrl-C) the children are stopped, else awaited
        errors = []
        for pid, r in children:
            if not ok:
                os.kill(pid, signal.SIGKILL)
            with os.fdopen(r, "rb") as f:
                msg = f.read().decode(errors="replace")  # until the child exits
            try:
                status = os.waitpid(pid, 0)[1]
            except ChildProcessError:  # SIGCHLD ignored: reaped already (render checks counts)
                status = 0
            if status or msg:
                errors.append(msg or f"exit status {status}")
    if errors:
        raise RuntimeError("a render pipeline failed in its child process:\n" + errors[0])


def _blocks(npix: int, spp: int, pipelines: int) -> list[tuple[int, int, int]]:
    """(first pixel, pixel count, samples per batch) of each pixel block: blocks of up to
    SAMPLES_PER_BATCH samples per batch and BATCH_PATHS paths, split further into up to
    BLOCKS_PER_PIPELINE blocks per pipeline where the batches stay BATCH_PATHS long (a small
    image at many spp), so that the pipelines can share the work."""
    n = -(-npix // max(1, BATCH_PATHS // min(spp, SAMPLES_PER_BATCH)))
    n = max(n, min(BLOCKS_PER_PIPELINE * pipelines, npix * spp // BATCH_PATHS, npix))
    block = -(-npix // n)
    per = max(1, min(spp, BATCH_PATHS // block))
    return [(p0, min(block, npix - p0), per) for p0 in range(0, npix, block)]


def validate_args(scene: str, spp: int, width: int, height: int, max_depth: int, rr_depth: int,
                  frame: int = 0, seed: int = 0) -> None:
    """Raise ValueError naming the first bad argument (before any tracing starts)."""
    known = scene_names()
    if not isinstance(scene, Scene) and scene not in known:
        raise ValueError(f"unknown scene {scene!r}; known scenes: {', '.join(known)}")
    checks = [
        ("spp", spp, 1 <= spp <= MAX_SPP, f"between 1 and {MAX_SPP}"),
        ("width", width, width >= 1, ">= 1"),
        ("height", height, height >= 1, ">= 1"),
        ("max_depth", max_depth, max_depth == -1 or max_depth >= 1, "-1 (unbounded) or >= 1"),
        ("rr_depth", rr_depth, rr_depth >= 1, ">= 1"),
        ("frame", frame, frame >= 0, ">= 0"),
        ("seed", seed, 0 <= seed < 2 ** 63, "in [0, 2^63)"),
    ]
    for name, value, ok, want in checks:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {value!r}")
        if not ok:
            raise ValueError(f"{name} must be {want}, got {value}")
    if width * height > MAX_PIXELS:
        raise ValueError(f"image of {width}x{height} pixels exceeds the limit of {MAX_PIXELS}")


def check_writable(path) -> None:
    """Make sure an EXR can be written at ``path`` (creating missing parent directories), or
    raise ValueError saying why not."""
    path = Path(path)
    if path.suffix.lower() != ".exr":
        raise ValueError(f"output path {path} must end in .exr")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create output directory {parent}: {exc.strerror}") from exc
    if path.is_dir():
        raise ValueError(f"output path {path} is a directory")
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise ValueError(f"output path {path} is not writable")


def render(scene: str | Scene, *, spp: int, seed: int = 0, width: int, height: int, max_depth: int = 5,
           rr_depth: int = 5, frame: int = 0, quiet: bool = True, threads: int = 2,
           lights: str = "power", ris_m: int = 32, restir=None, jitter: bool = False,
           pool=None, gi: str = "path", restir_gi=None) -> Render:
    """Render ``scene`` (a built-in name or a Scene) at ``spp`` samples per pixel.

    ``lights`` is the light-sampling strategy of the first vertex (``tracer.many_lights``):
    "uniform" or "power" selection (NEE with MIS, at every vertex), "ris" (``ris_m``
    candidates) or "restir" (ReSTIR DI; ``restir``, a ``tracer.restir.ReSTIR`` for (height,
    width) and spp chains, carries reservoirs across the frames of a sequence).

    ``jitter``: offset every sample of frame k by the sub-pixel jitter ``halton_jitter(k)``
    (Halton 2, 3, centred on 0, in pixels; ``tracer.camera``), for temporal anti-aliasing; it is
    in ``Render.jitter`` and the header (``jitter_x``, ``jitter_y``). Off by default.

    Returns a Render whose frame holds every AOV of DESIGN.md; ``motion`` is the offset to the
    previous frame of the scene's camera path (zero for frame 0), always of the un-jittered
    cameras (Karis 2014: reprojection uses un-jittered motion).

    ``gi``: "path" (path tracing) or "restir" (ReSTIR GI, ``tracer.restir_gi``: the first
    vertex's indirect light resampled; ``restir_gi``, a ``restir_gi.ReSTIRGI`` for (height,
    width) and spp chains, carries its reservoirs across the frames of a sequence).

    ``pool``: a ``tracer.Pipelines`` made for this scene, whose pipelines (forked once) trace
    the render instead of ``threads`` pipelines forked for it; same image, bit for bit.
    """
    validate_args(scene, spp, width, height, max_depth, rr_depth, frame, seed)
    if not isinstance(jitter, (bool, np.bool_)):
        raise ValueError(f"jitter must be True or False, got {jitter!r}")
    if lights not in LIGHT_STRATEGIES:
        raise ValueError(f"unknown lights {lights!r}; known: {', '.join(LIGHT_STRATEGIES)}")
    if gi not in GI_MODES:
        raise ValueError(f"unknown gi {gi!r}; known: {', '.join(GI_MODES)}")
    sc = scene if isinstance(scene, Scene) else get_scene(scene)
    threads = threads if pool is None else pool.count
    cam = sc.camera(frame, jitter)
    stream = frame_seed(seed, frame)  # independent noise in every frame of a sequence
    npix = width * height
    blocks = _blocks(npix, spp, max(1, threads))
    n_batches = sum(-(-spp // per) for _, _, per in blocks)
    threads = max(1, min(threads, len(blocks)))
    job = _Job(cam, stream, width, height, spp, max_depth, rr_depth, blocks, n_batches)
    start, cpu0 = time.perf_counter(), _cpu_seconds()
    table = uniform_lights(sc.lights) if lights == "uniform" else None
    if lights in ("ris", "restir"):
        if lights == "restir" and restir is None:
            restir = new_restir(width, height, spp)
        job.direct0 = first_vertex_direct(sc, frame, spp=spp, seed=stream, width=width,
                                          height=height, strategy=lights, ris_m=ris_m,
                                          restir=restir, jitter=jitter)
    job.table = table
    if gi == "restir":
        if restir_gi is None:
            restir_gi = new_restir_gi(width, height, spp)
        g = first_vertex_gi(sc, frame, spp=spp, seed=stream, width=width, height=height,
                            max_depth=max_depth, rr_depth=rr_depth, state=restir_gi,
                            jitter=jitter, lights=table)
        job.direct0 = g["direct0"] if job.direct0 is None else job.direct0
        job.indirect0 = g["indirect0"]
    with Progress(n_batches, f"{sc.name} {width}x{height} {spp}spp", quiet=quiet) as bar:
        centre = []  # objectid and motion: traced by pipeline 0 while the others start
        prelude = lambda: centre.extend(_centre_pass(sc, width, height, frame, cam))  # noqa: E731
        if pool is not None:
            stats, info, child_cpu = pool.run(sc, job, bar, prelude)
        else:
            stats, info, child_cpu = _fork_per_render(sc, job, threads, bar, prelude)
        if info[:, 1].sum() != n_batches:  # e.g. a child killed without a status to tell
            raise RuntimeError(f"render pipelines traced {info[:, 1].sum():.0f} of "
                               f"{n_batches} batches")
        bar.update(n_batches - bar.done)
    seconds = time.perf_counter() - start

    img = _frame(stats, width, height, spp, *centre)
    header = {"scene": sc.name, "spp": spp, "seed": seed, "width": width, "height": height,
              "frame": frame, "max_depth": max_depth, "rr_depth": rr_depth, "lights": lights, "gi": gi,
              "renderer": "jaxdenoise tracer (numpy + embreex wavefront path tracer)",
              "pixel_filter": "box", "miss_depth": MISS_DEPTH, "miss_albedo": 1.0,
              "emitter_albedo": 1.0, "miss_normal": 0.0, "miss_objectid": 0, "miss_roughness": 0.0,
              "diffuse_roughness": 1.0, "objectid_names": ",".join(sc.object_names),
              "variance": "of the pixel mean of luminance Y (Rec. 709); 0 when spp = 1",
              "objectid_motion": "from one ray through the pixel centre",
              "jitter": "halton(2,3) of frame + 1, centred" if jitter else "none",
              "jitter_convention": "pixel (i, j) covers [i + jitter_x, i + 1 + jitter_x) x "
                                   "[j + jitter_y, j + 1 + jitter_y) of the un-jittered image; "
                                   "motion is of the un-jittered cameras",
              **cam.header()}
    embree_s = float(info[:, 0].sum())
    run_stats = {"seconds": seconds, "embree_seconds": embree_s,
                 "embree_share": embree_s / max(seconds * len(info), 1e-12),
                 "samples_per_s": npix * spp / max(seconds, 1e-12), "pipelines": len(info),
                 "cpu_seconds": _cpu_seconds() - cpu0 + child_cpu}
    return Render(img, header, run_stats, tuple(cam.jitter))


def _frame(total: _Stats, width: int, height: int, spp: int, objectid, motion) -> Frame:
    """Turn accumulated sums into the HWC Frame (objectid and motion from ``_centre_pass``)."""
    hw = lambda a: np.ascontiguousarray(a.reshape(height, width, -1), dtype=np.float32)  # noqa
    rows = np.cumsum([0] + [c for _, c in PATH_CHANNELS])
    s = {k: total.sums[a:b].T for (k, _), a, b in zip(PATH_CHANNELS, rows, rows[1:])}  # (npix, C)
    direct, indirect = hw(s["direct"] / spp), hw(s["indirect"] / spp)
    nrm = s["normal"]
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    var = (total.m2 / max(spp - 1, 1) / spp if spp > 1 else np.zeros_like(total.m2)).T
    return Frame(color=direct + indirect, albedo=hw(s["albedo"] / spp), normal=hw(nrm),
                 depth=hw(s["depth"] / spp), variance=hw(var[:, 0]), direct=direct,
                 indirect=indirect, direct_variance=hw(var[:, 1]),
                 indirect_variance=hw(var[:, 2]), motion=motion, objectid=objectid,
                 roughness=hw(s["roughness"] / spp))


def _centre_pass(sc, width: int, height: int, frame: int, cam):
    """objectid (H, W, 1) uint32 and motion (H, W, 2) from rays through the pixel centres.

    objectid: centre rays of ``cam`` (jittered, like the samples). Motion: of the un-jittered
    cameras, where the un-jittered centre ray's first hit (or, for a miss, the point MISS_DEPTH
    along it) projects in the previous frame's camera, minus the pixel centre; zero for frame 0.
    """
    y, x = np.divmod(np.arange(width * height), width)
    o, d = cam.rays(x + 0.5, y + 0.5, width, height)
    hit = sc.embree().run(o, d, output=1)
    tri = hit["primID"]
    objectid = np.where(tri >= 0, sc.object_id[np.maximum(tri, 0)], 0).astype(np.uint32)
    motion = np.zeros((width * height, 2), np.float32)
    if frame > 0:
        if cam != sc.camera(frame):
            o, d = sc.camera(frame).rays(x + 0.5, y + 0.5, width, height)
            hit = sc.embree().run(o, d, output=1)
            tri = hit["primID"]
        t = np.where(tri >= 0, hit["tfar"], MISS_DEPTH)
        p = o + t[:, None] * d
        prev = sc.camera(frame - 1).project(p.astype(np.float64), width, height)
        motion = (prev - np.stack([x + 0.5, y + 0.5], axis=1)).astype(np.float32)
    return objectid.reshape(height, width, 1), motion.reshape(height, width, 2)


def render_sequence(scene: str, *, frames: int, first: int = 0, **kwargs) -> list[Render]:
    """Frames first .. first + frames - 1 of the scene's camera path (motion vectors filled);
    ``kwargs`` go to ``render`` (``jitter=True``: frame k gets ``halton_jitter(k)``). Several
    frames on several pipelines share one ``tracer.Pipelines`` pool (forked once)."""
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if kwargs.get("lights") == "restir" and kwargs.get("restir") is None:  # one state for all
        kwargs["restir"] = new_restir(kwargs["width"], kwargs["height"], kwargs["spp"])
    if kwargs.get("gi") == "restir" and kwargs.get("restir_gi") is None:
        kwargs["restir_gi"] = new_restir_gi(kwargs["width"], kwargs["height"], kwargs["spp"])
    threads = kwargs.pop("threads", 2)
    if kwargs.get("pool") is not None or frames == 1 or threads == 1 or not hasattr(os, "fork"):
        return [render(scene, frame=first + f, threads=threads, **kwargs) for f in range(frames)]
    from .pipelines import Pipelines  # (which imports this module)

    sc = scene if isinstance(scene, Scene) else get_scene(scene)
    with Pipelines(sc, threads) as pool:  # one fork for all the frames
        return [render(sc, frame=first + f, pool=pool, **kwargs) for f in range(frames)]
