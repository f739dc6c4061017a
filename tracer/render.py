"""Rendering a frame: the arguments checked, pixel blocks traced on parallel pipelines
(``tracer.workers``), per-pixel statistics turned into the buffers of a Render.

The image is cut into blocks of pixels, each traced in batches of about 32K paths (the block's
pixels times a run of sample indices), in sample order, so that the result depends neither on
timing nor on the pipeline count.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from tqdm import tqdm

from .exr import split_channels, write_exr
from .gi_paths import GI_MODES, first_vertex_gi, first_vertices
from .integrator import MISS_DEPTH, PATH_CHANNELS, with_first_vertex_light
from .many_lights import STRATEGIES as LIGHT_STRATEGIES
from .many_lights import first_vertex_direct, new_restir, uniform_lights
from .pipelines import Pipelines
from .restir_gi import new_restir_gi
from .rng import frame_seed, path_keys, uniform2
from .samples import SampleBuffers, check_samples, samples_path, write_samples
from .scene import Scene
from .scenes import get_scene, scene_names
from .workers import Job, Stats, cpu_seconds, fork_per_render, stats_of_paths

# 32K paths: fewer numpy calls per path than 8K, arrays still in a core's L2 cache
BATCH_PATHS = 1 << 15
SAMPLES_PER_BATCH = 16  # a batch holds up to 16 samples of each of its pixels: fewer merges
BLOCKS_PER_PIPELINE = 4  # at least this many blocks per pipeline where batches stay full
MAX_SPP = 1 << 20
MAX_PIXELS = 1 << 24


@dataclasses.dataclass
class Render:
    """A rendered frame: ``buffers`` (field name -> (H, W, C) numpy array: float32, objectid
    uint32; the fields and names of ``tracer.exr.CHANNELS``, every one present), ``header``
    (EXR attributes) and ``stats`` (timings: seconds, embree_seconds, samples_per_s);
    ``jitter``: the camera's sub-pixel offset (jx, jy) in pixels, (0, 0) when off: pixel (i, j)
    covers [i + jx, i + 1 + jx) x [j + jy, j + 1 + jy) of the un-jittered image;
    ``samples``: each sample's outputs, a ``tracer.samples.SampleBuffers`` of (H, W, spp, C)
    arrays, for ``render(samples=True)``, else None.

    ``jaxdenoise.frame.frame_from_render(r)`` turns it into a jaxdenoise Frame."""

    buffers: dict[str, np.ndarray]
    header: dict
    stats: dict
    jitter: tuple[float, float] = (0.0, 0.0)
    samples: SampleBuffers | None = None

    def channels(self) -> dict[str, np.ndarray]:
        """EXR channel name (DESIGN.md) -> (H, W) array."""
        return split_channels(self.buffers)

    def write(self, path) -> None:
        """Write the EXR (every channel, the header) to ``path``, atomically; with samples,
        first the per-sample EXR ``tracer.samples.samples_path(path)`` (its name is in the
        main file's header as ``sample_file``)."""
        header = self.header
        if self.samples is not None:
            side = samples_path(path)
            write_samples(side, self.samples, self.header)
            header = dict(header, sample_file=side.name)
        write_exr(path, self.channels(), header)


def pixel_blocks(npix: int, spp: int, pipelines: int) -> list[tuple[int, int, int]]:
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
           pool=None, gi: str = "path", restir_gi=None, samples: bool = False) -> Render:
    """Render ``scene`` (a built-in name or a Scene) at ``spp`` samples per pixel.

    ``lights`` is the light-sampling strategy of the first vertex (``tracer.many_lights``):
    "uniform" or "power" selection (NEE with MIS, at every vertex), "ris" (``ris_m``
    candidates) or "restir" (ReSTIR DI; ``restir``, a ``tracer.restir.ReSTIR`` for (height,
    width) and spp chains, carries reservoirs across the frames of a sequence).

    ``jitter``: offset every sample of frame k by the sub-pixel jitter ``halton_jitter(k)``
    (Halton 2, 3, centred on 0, in pixels; ``tracer.camera``), for temporal anti-aliasing; it is
    in ``Render.jitter`` and the header (``jitter_x``, ``jitter_y``). Off by default.

    Returns a Render whose buffers hold every AOV of DESIGN.md; ``motion`` is the offset to the
    previous frame of the scene's camera path (zero for frame 0), always of the un-jittered
    cameras (Karis 2014: reprojection uses un-jittered motion).

    ``gi``: "path" (path tracing) or "restir" (ReSTIR GI, ``tracer.restir_gi``: the first
    vertex's indirect light resampled; ``restir_gi``, a ``restir_gi.ReSTIRGI`` for (height,
    width) and spp chains, carries its reservoirs across the frames of a sequence).

    ``pool``: a ``tracer.Pipelines`` made for this scene, whose pipelines (forked once) trace
    the render instead of ``threads`` pipelines forked for it; same image, bit for bit.

    ``samples``: also keep every sample's radiance and first-hit AOVs, ``Render.samples`` (a
    ``tracer.samples.SampleBuffers`` of (H, W, spp, C) float32 arrays; the buffers are the same,
    bit for bit); refused (ValueError) above ``tracer.samples.MAX_SAMPLES`` samples.
    """
    validate_args(scene, spp, width, height, max_depth, rr_depth, frame, seed)
    for name, flag in (("jitter", jitter), ("samples", samples)):
        if not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {flag!r}")
    if samples:
        check_samples(width, height, spp)
    if gi not in GI_MODES:
        raise ValueError(f"unknown gi {gi!r}; known: {', '.join(GI_MODES)}")
    if lights not in LIGHT_STRATEGIES:
        raise ValueError(f"unknown lights {lights!r}; known: {', '.join(LIGHT_STRATEGIES)}")
    sc = scene if isinstance(scene, Scene) else get_scene(scene)
    threads = threads if pool is None else pool.count
    cam = sc.camera(frame, jitter)
    stream = frame_seed(seed, frame)  # independent noise in every frame of a sequence
    npix = width * height
    blocks = pixel_blocks(npix, spp, max(1, threads))
    n_batches = sum(-(-spp // per) for _, _, per in blocks)
    threads = max(1, min(threads, len(blocks)))
    job = Job(cam, stream, width, height, spp, max_depth, rr_depth, blocks, n_batches,
              samples=bool(samples))
    start, cpu0 = time.perf_counter(), cpu_seconds()
    table = uniform_lights(sc.lights) if lights == "uniform" else None
    if lights in ("ris", "restir"):
        if lights == "restir" and restir is None:
            restir = new_restir(width, height, spp)
        job.direct0 = first_vertex_direct(sc, frame, spp=spp, seed=stream, width=width,
                                          height=height, strategy=lights, ris_m=ris_m,
                                          restir=restir, jitter=jitter)
    job.table = table
    centre = []  # objectid and motion: traced by pipeline 0 while the others start
    prelude = lambda: centre.extend(_centre_pass(sc, width, height, frame, cam))  # noqa: E731
    with tqdm(total=n_batches, desc=f"{sc.name} {width}x{height} {spp}spp", disable=quiet,
              delay=1.0, unit="batch") as bar:
        if gi == "restir":  # pipeline 0 makes ReSTIR GI's G-buffer too, meanwhile
            pts = []
            gi_prelude = lambda: (prelude(), pts.append(first_vertices(  # noqa: E731
                sc, cam, spp, seed=stream, width=width, height=height)))
            paths = dataclasses.replace(job, record=True, samples=False)
            stats, info, child_cpu = _trace(sc, paths, pool, threads, bar, gi_prelude)
        else:
            stats, info, child_cpu = _trace(sc, job, pool, threads, bar, prelude)
        if info[:, 1].sum() != n_batches:  # e.g. a child killed without a status to tell
            raise RuntimeError(f"render pipelines traced {info[:, 1].sum():.0f} of "
                               f"{n_batches} batches")
        bar.update(n_batches - bar.n)
    if gi == "restir":
        restir_gi = new_restir_gi(width, height, spp) if restir_gi is None else restir_gi
        stats = _restir_gi_stats(sc, job, stats.record, pts[0], restir_gi, frame, jitter)
    seconds = time.perf_counter() - start

    img = _buffers(stats, width, height, spp, *centre)
    per_sample = _sample_buffers(stats.samples, stream, width, height) if samples else None
    header = {"scene": sc.name, "spp": spp, "seed": seed, "width": width, "height": height,
              "frame": frame, "max_depth": max_depth, "rr_depth": rr_depth, "lights": lights, "gi": gi,
              **({"gi_form": "unbiased" if restir_gi.config.unbiased else "biased"}
                 if gi == "restir" else {}),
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
                 "cpu_seconds": cpu_seconds() - cpu0 + child_cpu}
    return Render(img, header, run_stats, tuple(cam.jitter), per_sample)


def _trace(sc: Scene, job: Job, pool, threads: int, bar, prelude):
    """Trace ``job`` on ``pool`` or on ``threads`` pipelines forked for it: (stats, info,
    CPU seconds of the children)."""
    if pool is not None:
        return pool.run(sc, job, bar, prelude)
    return fork_per_render(sc, job, threads, bar, prelude)


def _restir_gi_stats(sc: Scene, job: Job, record: dict, pts, state, frame: int,
                     jitter: bool) -> Stats:
    """The statistics of a ReSTIR GI render from its traced paths (``record``, the pipelines'
    ``Job(record=True)`` store) and their first vertices ``pts``: ReSTIR GI (``state``)
    resamples the first vertex's indirect light, and the paths' outputs become
    those of ``trace(direct0=..., indirect0=...)`` (the job's direct0, else the path tracer's
    own), without tracing them again."""
    w, h, spp = job.width, job.height, job.spp
    traced = {k: v.copy() for k, v in record.items()}  # a pool reuses its store
    g = first_vertex_gi(sc, frame, spp=spp, seed=job.stream, width=w, height=h,
                        max_depth=job.max_depth, rr_depth=job.rr_depth, state=state,
                        jitter=jitter, lights=job.table, traced=traced, pts=pts)
    direct0 = g["direct0"] if job.direct0 is None else job.direct0
    channels = with_first_vertex_light(traced["channels"], traced["emit0"], traced["front0"],
                                       direct0.reshape(-1, 3), g["indirect0"].reshape(-1, 3),
                                       job.max_depth)
    return stats_of_paths(job, channels)


def _buffers(total: Stats, width: int, height: int, spp: int, objectid, motion) -> dict:
    """Turn accumulated sums into the HWC buffers (objectid and motion from ``_centre_pass``)."""
    hw = lambda a: np.ascontiguousarray(a.reshape(height, width, -1), dtype=np.float32)  # noqa
    rows = np.cumsum([0] + [c for _, c in PATH_CHANNELS])
    s = {k: total.sums[a:b].T for (k, _), a, b in zip(PATH_CHANNELS, rows, rows[1:])}  # (npix, C)
    direct, indirect = hw(s["direct"] / spp), hw(s["indirect"] / spp)
    nrm = s["normal"]
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30)
    var = (total.m2 / max(spp - 1, 1) / spp if spp > 1 else np.zeros_like(total.m2)).T
    return dict(color=direct + indirect, albedo=hw(s["albedo"] / spp), normal=hw(nrm),
                depth=hw(s["depth"] / spp), variance=hw(var[:, 0]), direct=direct,
                indirect=indirect, direct_variance=hw(var[:, 1]),
                indirect_variance=hw(var[:, 2]), motion=motion, objectid=objectid,
                roughness=hw(s["roughness"] / spp))


def _sample_buffers(raw: np.ndarray, stream: int, width: int, height: int) -> SampleBuffers:
    """The SampleBuffers of a render from its per-path outputs ``raw`` (npix, spp, 14)
    (PATH_CHANNELS order on the last axis; copied: a pool reuses its store) and the paths' keys
    (for the offsets)."""
    spp = raw.shape[1]
    per = raw.reshape(height, width, spp, 14).copy()
    rows = np.cumsum([0] + [c for _, c in PATH_CHANNELS])
    s = {k: per[..., a:b] for (k, _), a, b in zip(PATH_CHANNELS, rows, rows[1:])}
    keys = path_keys(stream, np.arange(width * height)[None, :], np.arange(spp)[:, None])
    jx, jy = uniform2(keys, 0)  # the camera ray's position in its pixel (primary_directions)
    offset = np.stack([jx, jy], axis=-1).reshape(spp, height, width, 2).transpose(1, 2, 0, 3)
    return SampleBuffers(color=s["direct"] + s["indirect"], offset=np.ascontiguousarray(offset),
                         **s)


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
    sc = scene if isinstance(scene, Scene) else get_scene(scene)
    with Pipelines(sc, threads) as pool:  # one fork for all the frames
        return [render(sc, frame=first + f, pool=pool, **kwargs) for f in range(frames)]
