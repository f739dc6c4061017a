"""Training pairs for KPCN: procedural scenes (``tracer.procedural``) rendered at 1 to 64 spp,
each with a high-spp reference, cached as EXR under a git-ignored directory (``out/kpcn_data``).

A pair is (noisy Frame, reference colour (H, W, 3), spp). Pairs from other renderers' files
come from folders of renders named as ``studies.cross_renderer --render`` names them
(``folder_pairs``). Noisy renders of scene s use render
seeds 1000 s + log2(spp), its reference seed 10^6 + s, so no two images share samples.
Rendering goes scene by scene (reference first), so an interrupted run leaves usable scenes.

Render the data set (the shipped model used scenes 0-87 and colored rooms 1000-1031;
``studies/results/kpcn_training.md``)::

    nice -n 15 python -m jaxdenoise.kpcn.data --scenes 0-87,1000-1031 --size 80 --ref-spp 512
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from jaxdenoise.frame import Frame, frame_from_render
from jaxdenoise.progress import Progress

__all__ = ["CACHE", "SPPS", "Pair", "add_cache_options", "folder_pairs", "held_out_split",
           "load_pairs", "main", "procedural_scene", "reference_color", "render_cached",
           "scene_name", "scene_pairs", "seed_of"]

SPPS = (1, 2, 4, 8, 16, 32, 64)
CACHE = "out/kpcn_data"


class Pair(NamedTuple):
    frame: Frame            # noisy render, every AOV
    reference: np.ndarray   # (H, W, 3) reference colour
    spp: int
    name: str


def render_cached(scene: int, spp: int, seed: int, size: int,
                  cache_dir: str | None = CACHE, render: bool = True) -> Frame | None:
    """Frame of procedural scene ``scene`` at ``spp`` (``tracer.render_cached``: read from
    the cache when there). With ``render=False`` a missing cache entry gives None instead of a
    render."""
    from tracer.cache import cached_path
    from tracer.cache import render_cached as render_or_read
    from tracer.procedural import random_scene

    sc, opts = random_scene(scene), dict(spp=spp, seed=seed, width=size, height=size)
    if not render and (cache_dir is None or not cached_path(sc, cache_dir, **opts).is_file()):
        return None
    return frame_from_render(render_or_read(sc, cache_dir=cache_dir, **opts))


def seed_of(scene: int, spp: int) -> int:
    """The render seed of scene ``scene``'s noisy image at ``spp``: 1000 scene + log2(spp)."""
    return 1000 * scene + int(np.log2(spp))


def reference_color(scene: int, ref_spp: int, size: int, cache_dir: str | None = CACHE,
                    render: bool = True) -> np.ndarray | None:
    """(H, W, 3) reference colour of procedural scene ``scene`` (seed 10^6 + scene,
    ``render_cached``); None where it is not cached and ``render`` is False."""
    ref = render_cached(scene, ref_spp, 10**6 + scene, size, cache_dir, render)
    return None if ref is None else np.asarray(ref.color)


PROCEDURAL = "proc"  # a procedural scene's name: this prefix and its number


def scene_name(scene: int) -> str:
    """The name of procedural scene ``scene`` in training items: "proc<scene>"."""
    return f"{PROCEDURAL}{scene}"


def procedural_scene(item_name: str) -> str | None:
    """The procedural scene of a training item ("proc<s>/..." -> "proc<s>"), or None for an
    item of another renderer's files ("<folder>/<scene>/...")."""
    head = item_name.split("/")[0]
    number = head.removeprefix(PROCEDURAL)
    return head if number != head and number.isdigit() else None


def scene_pairs(scenes: Sequence[int], spps: Sequence[int], reference: Callable,
                noisy: Callable, *, label: str, quiet: bool = False, make=Pair,
                renders: int = 1) -> list:
    """``make(noisy(s, p), reference(s), p, "proc<s>/<p>spp")`` for every scene s and spp p,
    scene by scene and reference first (an interrupted run leaves usable scenes).

    ``reference(s)``: the scene's reference colour array, ``noisy(s, p)``: its noisy render(s)
    at p spp; either None where missing (not cached, not rendered), and then the scene is left
    out, as is a scene whose reference has a NaN or Inf (no training target). ``label``,
    ``renders`` (renders per image: the frames of a sequence): the progress bar's."""
    out = []
    with Progress(len(scenes) * renders * (len(spps) + 1), label, quiet=quiet) as bar:
        for s in scenes:
            ref = reference(s)
            images = [noisy(s, p) if ref is not None else None for p in spps]
            bar.update(renders * (len(spps) + 1), scene=s)
            if ref is None or any(f is None for f in images):
                continue
            if not np.all(np.isfinite(ref)):
                continue
            out += [make(f, ref, p, f"{scene_name(s)}/{p}spp") for f, p in zip(images, spps)]
    return out


def load_pairs(scenes: Sequence[int], *, size: int = 80, ref_spp: int = 512,
               spps: Sequence[int] = SPPS, cache_dir: str | None = CACHE,
               render: bool = True, quiet: bool = False) -> list[Pair]:
    """Pairs of every scene and spp (rendered and cached as needed). With ``render=False``
    only cached scenes (reference and every spp) are returned."""
    return scene_pairs(scenes, spps,
                       lambda s: reference_color(s, ref_spp, size, cache_dir, render),
                       lambda s, p: render_cached(s, p, seed_of(s, p), size, cache_dir, render),
                       label="kpcn data", quiet=quiet)


def folder_pairs(folder, quiet: bool = False) -> list[Pair]:
    """Pairs of a folder of another renderer's files: every noisy ``<scene>_<size>px_<spp>spp.exr``
    whose references ``<scene>_<size>px_ref<n>spp_s<seed>.exr`` (one or more, averaged) are
    there; named ``<folder name>/<scene>/<spp>spp``. Files are read by ``jaxdenoise.readers``
    (Mitsuba's and Cycles' layouts); a scene with a non-finite reference is left out."""
    import re
    from pathlib import Path

    from jaxdenoise.readers import read_frame

    folder = Path(folder)
    noisy = re.compile(r"^(?P<scene>.+)_(?P<size>\d+)px_(?P<spp>\d+)spp\.exr$")
    found = sorted(((m, p) for p in folder.glob("*.exr") if (m := noisy.match(p.name))),
                   key=lambda t: t[1].name)
    refs: dict[str, np.ndarray | None] = {}
    out = []
    with Progress(len(found), f"read {folder.name}", quiet=quiet) as bar:
        for m, path in found:
            key = f"{m['scene']}_{m['size']}px"
            if key not in refs:
                files = sorted(folder.glob(f"{key}_ref*spp_s*.exr"))
                imgs = [np.asarray(read_frame(f).frame.color, np.float64) for f in files]
                ref = np.mean(imgs, 0).astype(np.float32) if imgs else None
                refs[key] = ref if ref is not None and np.all(np.isfinite(ref)) else None
            bar.update(1, file=path.name)
            if refs[key] is not None:
                out.append(Pair(read_frame(path).frame, refs[key], int(m["spp"]),
                                f"{folder.name}/{m['scene']}/{m['spp']}spp"))
    return out


def held_out_split(folders, held_out, quiet: bool = False) -> tuple[list[Pair], list[Pair]]:
    """(training, held-out) pairs of ``folders`` (``folder_pairs``, each file read once): a pair
    is held out when its scene is ``proc<N>`` with N in ``held_out``."""
    held = {scene_name(n) for n in held_out}
    pairs = [p for folder in folders for p in folder_pairs(folder, quiet=quiet)]
    is_held = [p.name.split("/")[1] in held for p in pairs]
    return ([p for p, h in zip(pairs, is_held) if not h],
            [p for p, h in zip(pairs, is_held) if h])


def parse_range(text: str) -> list[int]:
    """'0-3,7' -> [0, 1, 2, 3, 7]."""
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out += range(int(a), int(b) + 1)
        elif part:
            out.append(int(part))
    return out


def add_cache_options(parser: argparse.ArgumentParser, *, size: int, ref_spp: int,
                      cache: str) -> None:
    """The options ``--size --ref-spp --cache`` of a command line that renders a training set,
    with their defaults."""
    parser.add_argument("--size", type=int, default=size, help="image width = height")
    parser.add_argument("--ref-spp", type=int, default=ref_spp,
                        help="samples of the references")
    parser.add_argument("--cache", default=cache, help="cache directory")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m jaxdenoise.kpcn.data",
                                description="Render (and cache as EXR) KPCN training pairs of "
                                            "procedural scenes.")
    p.add_argument("--scenes", default="0-55", help="scene numbers, e.g. 0-47,50")
    add_cache_options(p, size=80, ref_spp=512, cache=CACHE)
    a = p.parse_args(argv)
    pairs = load_pairs(parse_range(a.scenes), size=a.size, ref_spp=a.ref_spp, cache_dir=a.cache)
    print(f"{len(pairs)} pairs in {a.cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
