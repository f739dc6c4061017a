"""Render pipelines: the per-pixel statistics, the work of a render, one pipeline's loop, forks.

A pipeline claims the next unclaimed pixel block of a render (so a pipeline slowed by other
jobs on the machine takes fewer) and traces all its samples, batch by batch in sample order,
into the block's own rows of the per-pixel statistics. A pixel's statistics are thus made by one
pipeline in one order, and the result depends neither on timing nor on the pipeline count.
Pipeline 0 runs in the calling process and the others in forked child processes that write
into the statistics in shared memory: threads would share one GIL, and numpy's per-call
overhead holds it so much that threads run no faster than one pipeline. Without ``os.fork``
they are threads. ``tracer.render`` forks pipelines per render (``fork_per_render``);
``tracer.Pipelines`` keeps forked ones for many renders.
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

import numpy as np

from .heap import keep_freed_memory
from .integrator import PathBatch, trace
from .light_select import REC709_Y
from .rng import path_keys
from .scene import Scene

__all__ = ["POOL_PIPE_FDS", "RECORD_FIELDS", "Job", "Stats", "cpu_seconds", "fork_per_render",
           "fork_pipeline", "parallel", "record_bytes", "record_store", "run_pipeline",
           "sample_store", "shared_info", "stats_of_paths"]

_Y32 = REC709_Y.astype(np.float32)

# What a ``Job(record=True)`` keeps of every path (ReSTIR GI's initial samples): its outputs
# (``PathBatch.channels``, PATH_CHANNELS rows) and the first bounce ``integrator.trace(
# record=...)`` records, as (name, rows, dtype); the widest dtype first, so that every field
# of the store is aligned
RECORD_FIELDS = (("prim1", 1, np.int64), ("channels", 14, np.float32), ("w1", 3, np.float32),
                 ("pdf1", 1, np.float32), ("xs", 3, np.float32), ("emit0", 3, np.float32),
                 ("ok1", 1, np.bool_), ("front0", 1, np.bool_))


def record_bytes(paths: int) -> int:
    """Bytes of a ``record_store`` for ``paths`` paths."""
    return sum(rows * np.dtype(dt).itemsize for _, rows, dt in RECORD_FIELDS) * paths


def record_store(paths: int, buffer=None) -> dict:
    """The per-path arrays of RECORD_FIELDS ((rows, paths), or (paths,) for one row) as views
    of ``buffer`` (at least ``record_bytes(paths)`` bytes; None: a new zeroed anonymous
    shared mapping, seen by pipelines forked after it is made)."""
    buffer = mmap.mmap(-1, max(record_bytes(paths), 1)) if buffer is None else buffer
    out, offset = {}, 0
    for name, rows, dt in RECORD_FIELDS:
        a = np.frombuffer(buffer, dt, rows * paths, offset)
        out[name] = a if rows == 1 else a.reshape(rows, paths)
        offset += a.nbytes
    return out


class Stats:
    """Per-pixel accumulators of one pipeline: float64 sums of the averaged AOVs and, for the
    three luminances, count / mean / M2 merged batch by batch with Chan, Golub and LeVeque's
    pairwise update (the parallel form of Welford's algorithm; "Algorithms for computing the
    sample variance", 1983, eq. 2.1). All of them are rows of one (21, npix) float64 block,
    in anonymous shared memory when ``shared``, so that a forked pipeline's writes are seen by
    its parent (counts are whole numbers, exact in float64).

    ``samples``: where each path's outputs are also kept, a float32 (npix, spp, 14) array
    (PATH_CHANNELS order on the last axis: the layout of ``Render.samples``, so that the
    pipelines do the transposing; shared memory where they are forked), or None.

    ``record``: for a ``Job(record=True)``, the ``record_store`` of the render's spp * npix
    paths (path index sample * npix + pixel) that the pipelines fill instead of the
    statistics."""

    def __init__(self, npix: int, shared: bool = False, buffer=None, fresh: bool = True,
                 samples: np.ndarray | None = None, record: dict | None = None):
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
        self.samples = samples
        self.record = record

    def add(self, p0: int, count: int, m: int, batch, s0: int = 0) -> None:
        """Add a PathBatch of samples s0 .. s0 + m - 1 of pixels p0 .. p0 + count - 1
        (sample-major)."""
        sl = slice(p0, p0 + count)
        per_path = batch.channels.reshape(14, m, count)
        self.sums[:, sl] += per_path.sum(axis=1)
        if self.samples is not None:
            self.samples[sl, s0:s0 + m] = per_path.transpose(2, 1, 0)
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
class Job:
    """What a render's pipelines need besides the scene (picklable, for ``tracer.Pipelines``):
    blocks as ``tracer.render.pixel_blocks`` makes them; table: the Lights to sample (None: the
    scene's); direct0: (spp, npix, 3) first-vertex direct light of a many-light strategy, or
    None; indirect0: (spp, npix, 3) first-vertex indirect light of ReSTIR GI, or None;
    samples: whether each path's outputs are kept (``Stats.samples``); record: whether the
    paths' first bounces are kept (``Stats.record``) instead of the statistics."""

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
    samples: bool = False
    record: bool = False


def cpu_seconds(children: bool = False) -> float:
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


def sample_store(shape: tuple[int, ...], shared: bool) -> np.ndarray:
    """A zeroed float32 array of ``shape`` for ``Stats.samples``, in anonymous shared memory
    when ``shared`` (seen by pipelines forked after it is made)."""
    if not shared:
        return np.zeros(shape, np.float32)
    n = int(np.prod(shape))
    return np.frombuffer(mmap.mmap(-1, max(4 * n, 1)), np.float32, n).reshape(shape)


def shared_info(count: int) -> tuple[np.ndarray, np.ndarray]:
    """(info (count, 2): per pipeline seconds inside Embree and batches done; claimed (1,): the
    next unclaimed block), float64 in anonymous shared memory, zero."""
    info = np.frombuffer(mmap.mmap(-1, 16 * count + 8), np.float64)
    return info[:-1].reshape(count, 2), info[-1:]


def run_pipeline(k: int, sc: Scene, job: Job, stats: Stats, info: np.ndarray,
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
            rec = {} if job.record else None
            res = trace(sc, job.camera, np.tile(pix, m), np.repeat(samples, count),
                        seed=job.stream, width=job.width, height=job.height,
                        max_depth=job.max_depth, rr_depth=job.rr_depth, lights=job.table,
                        direct0=None if job.direct0 is None
                        else job.direct0[s0:s0 + m, p0:p0 + count].reshape(-1, 3), keys=keys,
                        indirect0=None if job.indirect0 is None
                        else job.indirect0[s0:s0 + m, p0:p0 + count].reshape(-1, 3),
                        record=rec)
            if rec is None:
                stats.add(p0, count, m, res, s0)
            else:
                _keep_record(stats.record, {**rec, "channels": res.channels}, job, p0, count,
                             s0, m)
            info[k] += (res.embree_s, 1)
            if k == 0 and bar is not None:  # the children's progress is read from ``info``
                bar.update(int(info[:, 1].sum()) - bar.n)


def _keep_record(store: dict, rec: dict, job: Job, p0: int, count: int, s0: int,
                 m: int) -> None:
    """Write a batch's records (samples s0 .. s0 + m - 1 of pixels p0 .. p0 + count - 1,
    sample-major) into the render's ``record_store`` (path index sample * npix + pixel)."""
    npix = job.width * job.height
    for name, rows, _ in RECORD_FIELDS:
        dst = store[name].reshape(rows, job.spp, npix)[:, s0:s0 + m, p0:p0 + count]
        dst[:] = rec[name].reshape(rows, m, count)


def stats_of_paths(job: Job, channels: np.ndarray) -> Stats:
    """The statistics the pipelines of ``job`` would make of paths whose outputs are known:
    ``channels`` (14, spp * npix) (PATH_CHANNELS rows, path index sample * npix + pixel),
    added block by block and batch by batch as ``run_pipeline`` adds them (so the same, bit
    for bit), here in this process."""
    npix = job.width * job.height
    stats = Stats(npix, samples=sample_store((npix, job.spp, 14), False) if job.samples else None)
    per_sample = channels.reshape(14, job.spp, npix)
    for p0, count, per in job.blocks:
        for s0 in range(0, job.spp, per):
            m = min(per, job.spp - s0)
            ch = per_sample[:, s0:s0 + m, p0:p0 + count].reshape(14, m * count)
            stats.add(p0, count, m, PathBatch(ch[0:3], ch[3:6], ch[6:9], ch[9:12], ch[12:13],
                                              ch[13:14], 0.0, ch), s0)
    return stats


def fork_per_render(sc: Scene, job: Job, threads: int, bar, prelude=None):
    """Trace a render on ``threads`` pipelines forked for it (``parallel``): (stats, info,
    CPU seconds of the children, which the caller's own CPU time does not count)."""
    threads = max(1, min(threads, len(job.blocks)))
    npix = job.width * job.height
    stats = Stats(npix, shared=threads > 1,
                  samples=sample_store((npix, job.spp, 14), threads > 1) if job.samples else None,
                  record=record_store(npix * job.spp) if job.record else None)
    info, claimed = shared_info(threads)
    lock = multiprocessing.Lock()
    sc.embree(), sc.occluders(), sc.walls()  # BVHs built and committed before any fork
    before = cpu_seconds(children=True)
    parallel(lambda k: run_pipeline(k, sc, job, stats, info, claimed, lock, bar,
                                    prelude if k == 0 else None), threads)
    return stats, info, cpu_seconds(children=True) - before  # awaited children count


# The parent's ends of the pipes of every live ``tracer.Pipelines`` pool in this process. A
# forked child closes them all: holding a copy of a pool's job pipe, it would keep that pool's
# children from seeing the pipe close, and the pool's close() would wait for them forever.
POOL_PIPE_FDS: set[int] = set()


def fork_pipeline() -> int:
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


def parallel(work, count: int) -> None:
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
                pid = fork_pipeline()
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
