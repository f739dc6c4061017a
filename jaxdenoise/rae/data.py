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
import functools
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from jaxdenoise.frame import frame_from_render

from ..kpcn.data import add_cache_options, parse_range, scene_pairs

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

    scene = functools.lru_cache(maxsize=1)(lambda s: random_scene(s, moving=True))

    def clip(s, spp, seed):
        """The frames of scene ``s`` at ``spp`` (frame f of seed ``seed(f)``), or None."""
        out = [_frame(scene(s), f, spp, seed(f), size, cache_dir, render) for f in range(frames)]
        return None if any(f is None for f in out) else out

    def reference(s):
        refs = clip(s, ref_spp, lambda f: 2 * 10**7 + 100 * s + f)
        return None if refs is None else np.stack([np.asarray(r.color, np.float32) for r in refs])

    return scene_pairs(scenes, spps, reference,
                       lambda s, p: clip(s, p, lambda f: 10**5 * s + 100 * p + f),
                       label="rae data", quiet=quiet, make=Clip, renders=frames)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxdenoise.rae.data",
                                description="Render (and cache as EXR) training sequences of "
                                            "procedural scenes with a moving camera.")
    p.add_argument("--scenes", default="0-39", help="scene numbers, e.g. 0-39")
    p.add_argument("--frames", type=int, default=12, help="frames per sequence")
    add_cache_options(p, size=64, ref_spp=128, cache=CACHE)
    a = p.parse_args(argv)
    clips = load_clips(parse_range(a.scenes), frames=a.frames, size=a.size, ref_spp=a.ref_spp,
                       cache_dir=a.cache)
    print(f"{len(clips)} clips in {a.cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
