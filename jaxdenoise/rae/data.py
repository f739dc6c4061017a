"""Training sequences for the recurrent denoising autoencoder: procedural scenes
(``tracer.procedural.random_scene(n, moving=True)``: a small seeded orbit, dolly and rise of the
camera) rendered frame by frame at 1 and 2 spp with a high-spp reference per frame, cached as
EXR under a git-ignored directory (``out/rae_data``).

Seeds: the noisy frame f of scene s at spp p uses seed 10^5 s + 100 p + f, its reference
2 10^7 + 100 s + f, so no two images share samples. Rendering goes scene by scene (references
first), so an interrupted run leaves usable scenes; a rerun reads what is cached. The built-in
scenes (``tracer.scenes``) are never drawn here, so they stay a test set.

    nice -n 10 python -m jaxdenoise.rae.data --scenes 0-39 --frames 12 --size 64 --ref-spp 128
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from jaxdenoise.frame import frame_from_render
from jaxdenoise.progress import Progress

from ..kpcn.data import parse_range

__all__ = ["CACHE", "SPPS", "Clip", "load_clips", "main"]

CACHE = "out/rae_data"
SPPS = (1, 2)


class Clip(NamedTuple):
    frames: list            # T noisy Frames, every AOV
    reference: np.ndarray   # (T, H, W, 3) reference colour per frame
    spp: int
    name: str


def _frame(scene, f: int, spp: int, seed: int, size: int, cache_dir, render: bool):
    """Frame ``f`` of ``scene``'s path (``tracer.render_cached``), or None where it is not
    cached and ``render`` is off."""
    from tracer.cache import cached_path
    from tracer.cache import render_cached as render_or_read

    opts = dict(spp=spp, seed=seed, width=size, height=size, frame=f)
    if not render and not cached_path(scene, cache_dir, **opts).is_file():
        return None
    return frame_from_render(render_or_read(scene, cache_dir=cache_dir, **opts))


def load_clips(scenes: Sequence[int], *, frames: int = 12, size: int = 64, ref_spp: int = 128,
               spps: Sequence[int] = SPPS, cache_dir: str = CACHE, render: bool = True,
               quiet: bool = False) -> list[Clip]:
    """One clip per scene and spp (rendered and cached as needed); with ``render=False`` only
    the scenes cached completely. A scene whose reference has a NaN or Inf is left out."""
    from tracer.procedural import random_scene

    out = []
    with Progress(len(scenes) * frames * (len(spps) + 1), "rae data", quiet=quiet) as bar:
        for s in scenes:
            sc = random_scene(s, moving=True)
            refs = [_frame(sc, f, ref_spp, 2 * 10**7 + 100 * s + f, size, cache_dir, render)
                    for f in range(frames)]
            bar.update(frames, scene=s)
            noisy = {}
            for p in spps:
                noisy[p] = [_frame(sc, f, p, 10**5 * s + 100 * p + f, size, cache_dir, render)
                            if refs[f] is not None else None for f in range(frames)]
                bar.update(frames)
            if any(r is None for r in refs) or any(f is None for v in noisy.values() for f in v):
                continue
            ref = np.stack([np.asarray(r.color, np.float32) for r in refs])
            if not np.all(np.isfinite(ref)):
                continue
            out += [Clip(noisy[p], ref, p, f"proc{s}/{p}spp") for p in spps]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxdenoise.rae.data",
                                description="Render (and cache as EXR) training sequences of "
                                            "procedural scenes with a moving camera.")
    p.add_argument("--scenes", default="0-39", help="scene numbers, e.g. 0-39")
    p.add_argument("--frames", type=int, default=12, help="frames per sequence")
    p.add_argument("--size", type=int, default=64, help="image width = height")
    p.add_argument("--ref-spp", type=int, default=128, help="samples of the references")
    p.add_argument("--cache", default=CACHE, help="cache directory")
    a = p.parse_args(argv)
    clips = load_clips(parse_range(a.scenes), frames=a.frames, size=a.size, ref_spp=a.ref_spp,
                       cache_dir=a.cache)
    print(f"{len(clips)} clips in {a.cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
