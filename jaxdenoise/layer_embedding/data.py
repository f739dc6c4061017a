"""Training pairs for the layer-embedding denoiser: procedural scenes (``tracer.procedural``)
rendered with per-sample output (``render(..., samples=True)``) at a few spp, each with a
high-spp reference, cached as EXR under a git-ignored directory (``out/layer_data``).

A pair is a ``kpcn.data.Pair``: (noisy Frame with ``samples``, reference colour (H, W, 3), spp,
name). The noisy render of scene s at spp p is ``NAME.exr`` with its ``NAME.samples.exr``
beside it (``tracer.samples``), NAME being ``tracer.cache.cached_path``'s name for that render
(so a change of the tracer renders anew); its seed is ``kpcn.data``'s, 1000 s + log2(p), the
reference's 10^6 + s (``kpcn.data.render_cached``, the same cache directory), so no two images
share samples. Rendering goes scene by scene (reference first, then each spp), each file
written atomically, so an interrupted run leaves usable scenes and a rerun renders only what
is missing.

Render the data set (``studies/results/layer_embedding_training.md``)::

    nice -n 10 python -m jaxdenoise.layer_embedding.data --scenes 0-55 --spp 2,4,8
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ..frame import frame_from_render
from ..kpcn.data import (Pair, add_cache_options, parse_range, reference_color, scene_pairs,
                         seed_of)

__all__ = ["CACHE", "SPPS", "load_pairs", "main", "noisy_path", "read_noisy", "render_noisy", "seed_of"]

CACHE = "out/layer_data"
SPPS = (2, 4, 8)


def noisy_path(scene: int, spp: int, size: int, cache_dir: str = CACHE) -> Path:
    """Where the noisy render of procedural scene ``scene`` at ``spp`` is cached."""
    from tracer.cache import cached_path
    from tracer.procedural import random_scene

    return cached_path(random_scene(scene), cache_dir, spp=spp, seed=seed_of(scene, spp),
                       width=size, height=size)


def read_noisy(path):
    """The Frame (with ``samples``) of a cached noisy render ``path``."""
    from ..readers import read_frame
    from ..samples import with_samples

    return with_samples(read_frame(path).frame, path)


def render_noisy(scene: int, spp: int, size: int, cache_dir: str = CACHE,
                 render: bool = True):
    """Frame (with samples) of procedural scene ``scene`` at ``spp``, read from the cache or
    rendered and written there; None when missing and ``render`` is False."""
    import tracer
    from tracer.procedural import random_scene
    from tracer.samples import samples_path

    path = noisy_path(scene, spp, size, cache_dir)
    if path.is_file() and samples_path(path).is_file():
        return read_noisy(path)
    if not render:
        return None
    r = tracer.render(random_scene(scene), spp=spp, seed=seed_of(scene, spp), width=size,
                      height=size, samples=True, quiet=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    r.write(path)
    return frame_from_render(r)


def load_pairs(scenes: Sequence[int], *, size: int = 64, ref_spp: int = 512,
               spps: Sequence[int] = SPPS, cache_dir: str = CACHE, render: bool = True,
               quiet: bool = False) -> list[Pair]:
    """Pairs of every scene and spp (rendered and cached as needed). With ``render=False``
    only scenes whose reference and every spp are cached are returned."""
    return scene_pairs(scenes, spps,
                       lambda s: reference_color(s, ref_spp, size, cache_dir, render),
                       lambda s, p: render_noisy(s, p, size, cache_dir, render),
                       label="layer data", quiet=quiet)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxdenoise.layer_embedding.data",
                                description="Render (and cache as EXR, with per-sample files) "
                                            "training pairs of procedural scenes.")
    p.add_argument("--scenes", default="0-55", help="scene numbers, e.g. 0-47,50")
    p.add_argument("--spp", default=",".join(map(str, SPPS)), help="noisy spps, e.g. 2,4,8")
    add_cache_options(p, size=64, ref_spp=512, cache=CACHE)
    a = p.parse_args(argv)
    pairs = load_pairs(parse_range(a.scenes), size=a.size, ref_spp=a.ref_spp,
                       spps=parse_range(a.spp), cache_dir=a.cache)
    print(f"{len(pairs)} pairs in {a.cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
