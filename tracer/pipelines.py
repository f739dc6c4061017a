"""Render pipelines that outlive a render: child processes forked once, fed render after render.

``render`` forks its extra pipelines for every render. Each fork costs the children (and the
parent, while they live) a copy-on-write page fault on the first write to every page of the
heap they share, a fixed cost per render that a small image feels most. A ``Pipelines`` pool
forks its children once; later renders reuse their warm heaps (``studies.bench_tracer``
measures both ways).

A child is a copy of this process at its fork, so it knows only the scene it was forked with:
a pool is made for one Scene. The work of a render (camera, seed, sizes, depths, light table,
pixel blocks: ``tracer.workers.Job``) goes to the children pickled through a pipe; the
statistics (and, for ``render(samples=True)``, each path's outputs) come back through shared
memory allocated before the fork, sized for the largest render so far (a larger one re-forks
the children). Blocks are claimed as in a forked render, so a pool gives
the same image, bit for bit, as ``render(threads=count)``.

    with tracer.Pipelines(scene, count=2) as pool:
        for seed in range(8):
            tracer.render(scene, spp=16, width=256, height=256, seed=seed, pool=pool)
"""

from __future__ import annotations

import mmap
import multiprocessing
import os
import pickle
import signal
import struct
import traceback

import numpy as np

from .scene import Scene
from .workers import (
    POOL_PIPE_FDS,
    Job,
    Stats,
    cpu_seconds,
    fork_pipeline,
    record_bytes,
    record_store,
    run_pipeline,
)


def _send(fd: int, data: bytes) -> None:
    data = struct.pack("<Q", len(data)) + data
    while data:
        data = data[os.write(fd, data):]


def _recv(fd: int) -> bytes | None:
    """One message written by ``_send``, or None at end of file (the writer is gone)."""
    head = _read_exactly(fd, 8)
    return None if head is None else _read_exactly(fd, struct.unpack("<Q", head)[0])


def _read_exactly(fd: int, n: int) -> bytes | None:
    parts = []
    while n:
        chunk = os.read(fd, min(n, 1 << 20))
        if not chunk:
            return None
        parts.append(chunk)
        n -= len(chunk)
    return b"".join(parts)


def _running(child) -> bool:
    try:
        return os.waitpid(child[0], os.WNOHANG) == (0, 0)
    except ChildProcessError:  # reaped already (SIGCHLD ignored): gone
        return False


class Pipelines:
    """``count`` render pipelines for renders of ``scene``: pipeline 0 runs in the calling
    process, 1 .. count - 1 in child processes forked at the first render (or when an image
    outgrows the shared statistics). ``close()`` (or leaving a ``with`` block) ends them;
    they also end by themselves when this process does (their pipe closes)."""

    def __init__(self, scene: Scene, count: int = 2):
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"count must be an integer >= 1, got {count!r}")
        if not isinstance(scene, Scene):
            raise ValueError(f"a pool is made for a Scene, got {scene!r}")
        self.scene, self.count = scene, count
        self.capacity = 0  # pixels the shared statistics hold
        self.sample_capacity = 0  # float32 values the shared per-sample store holds
        self.record_capacity = 0  # paths the shared first-bounce records hold
        self.children: list[tuple[int, int, int]] = []  # (pid, job fd, reply fd)
        self.local: list[int] = []  # pipelines whose fork failed: they run here, after 0

    def __enter__(self) -> "Pipelines":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001  (interpreter shutdown: the pipes close anyway)
            pass

    def close(self, kill: bool = False) -> None:
        """End the children: their job pipe closes and they exit (or, ``kill``, SIGKILL)."""
        for pid, job_fd, reply_fd in self.children:
            POOL_PIPE_FDS.difference_update((job_fd, reply_fd))
            if kill:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:  # gone and reaped already
                    pass
            os.close(job_fd)
            os.close(reply_fd)
            try:
                os.waitpid(pid, 0)
            except ChildProcessError:  # SIGCHLD ignored: reaped already
                pass
        self.children = []

    def _start(self, npix: int, sample_floats: int = 0, record_paths: int = 0) -> None:
        """Fork the children with shared statistics for ``npix`` pixels, a shared store of
        ``sample_floats`` per-sample values and one of ``record_paths`` paths' records."""
        self.close()
        self.capacity, self.sample_capacity, self.local = npix, sample_floats, []
        self.record_capacity = record_paths
        self.shared = mmap.mmap(-1, 8 * (21 * npix + 2 * self.count + 1))
        # untouched pages cost nothing; once written they stay until the pool closes
        self.sample_shared = mmap.mmap(-1, max(4 * sample_floats, 1))
        self.record_shared = mmap.mmap(-1, max(record_bytes(record_paths), 1))
        whole = np.frombuffer(self.shared, np.float64)
        self.info = whole[21 * npix:-1].reshape(self.count, 2)
        self.claimed = whole[-1:]
        self.lock = multiprocessing.Lock()
        self.scene.embree(), self.scene.occluders(), self.scene.walls()  # BVHs before the fork
        if not hasattr(os, "fork"):  # (threads would share one GIL: no faster)
            self.local = list(range(1, self.count))
            return
        for k in range(1, self.count):
            job_r, job_w = os.pipe()
            reply_r, reply_w = os.pipe()
            try:
                pid = fork_pipeline()  # the child closes the other pools' (and siblings') pipes
            except OSError:
                for fd in (job_r, job_w, reply_r, reply_w):
                    os.close(fd)
                self.local.append(k)
                continue
            if pid == 0:
                try:
                    for fd in (job_w, reply_r):  # this child's parent ends
                        os.close(fd)
                    self._serve(k, job_r, reply_w)
                finally:
                    os._exit(0)
            os.close(job_r)
            os.close(reply_w)
            self.children.append((pid, job_w, reply_r))
            POOL_PIPE_FDS.update((job_w, reply_r))

    def _serve(self, k: int, job_fd: int, reply_fd: int) -> None:
        """A child's loop: run pipeline k of each job; reply its CPU seconds, or a traceback."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
        while (msg := _recv(job_fd)) is not None:
            cpu0 = cpu_seconds()
            try:
                job = pickle.loads(msg)
                stats = Stats(job.width * job.height, buffer=self.shared, fresh=False,
                              samples=self._samples(job), record=self._record(job))
                run_pipeline(k, self.scene, job, stats, self.info, self.claimed, self.lock)
                _send(reply_fd, pickle.dumps(cpu_seconds() - cpu0))
            except BaseException:  # noqa: BLE001  (reported to the parent, never raised)
                _send(reply_fd, pickle.dumps(traceback.format_exc()[-60000:]))

    def _samples(self, job: Job) -> np.ndarray | None:
        """The (npix, spp, 14) float32 view of the shared per-sample store for ``job``, or None
        when the job keeps no samples."""
        if not job.samples:
            return None
        shape = (job.width * job.height, job.spp, 14)
        return np.frombuffer(self.sample_shared, np.float32, int(np.prod(shape))).reshape(shape)

    def _record(self, job: Job) -> dict | None:
        """The ``record_store`` views of the shared records for ``job``, or None when the job
        keeps none."""
        return record_store(job.spp * job.width * job.height, self.record_shared) \
            if job.record else None

    def run(self, scene: Scene, job: Job, bar=None, prelude=None):
        """Trace ``job`` on the pool: (stats, info, CPU seconds of the children); ``prelude``
        as in ``tracer.workers.run_pipeline``. ``stats.samples`` and ``stats.record`` are
        views of the pool's shared memory, overwritten by its next render: copy what you
        keep."""
        if scene is not self.scene:
            raise ValueError(f"this pool was made for scene {self.scene.name!r} (one Scene "
                             f"object); make a Pipelines for {scene.name!r}")
        npix = job.width * job.height
        need = job.spp * 14 * npix if job.samples else 0
        paths = job.spp * npix if job.record else 0
        if (npix > self.capacity or need > self.sample_capacity
                or paths > self.record_capacity or not all(map(_running, self.children))):
            self._start(max(npix, self.capacity), max(need, self.sample_capacity),
                        max(paths, self.record_capacity))
        stats = Stats(npix, buffer=self.shared, samples=self._samples(job),  # zeroed here
                      record=self._record(job))
        if stats.samples is not None:
            stats.samples[:] = 0
        self.info[:] = 0
        self.claimed[:] = 0
        msg = pickle.dumps(job)
        child_cpu, errors = 0.0, []
        try:
            for child in self.children:
                _send(child[1], msg)
            run_pipeline(0, scene, job, stats, self.info, self.claimed, self.lock, bar, prelude)
            for k in self.local:
                run_pipeline(k, scene, job, stats, self.info, self.claimed, self.lock, bar)
            for pid, _, reply_fd in self.children:
                reply = _recv(reply_fd)
                value = None if reply is None else pickle.loads(reply)
                if isinstance(value, float):
                    child_cpu += value
                else:
                    errors.append(value or f"render pipeline process {pid} ended")
        except BaseException:  # e.g. Ctrl-C: unfinished jobs or unread replies; re-fork next
            self.close(kill=True)
            raise
        if errors:
            self.close(kill=True)
            raise RuntimeError("a render pipeline failed in its child process:\n" + errors[0])
        return stats, self.info, child_cpu
