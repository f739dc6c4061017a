"""Cross-renderer validation: our methods and Open Image Denoise on Mitsuba 3 and Cycles files.

    nice -n 10 python -m studies.cross_renderer --render [--size 192] [--ref-spp 4096]
    nice -n 10 python -m studies.cross_renderer [--size 192] [--ref-spp 4096]

``--render`` makes the set in ``out/cross_renderer/`` (not committed) from nothing: the scenes of
``studies.xr_scenes`` rendered by ``studies.render_mitsuba`` and ``studies.render_cycles`` (each
in its own process) at ``--spp`` (default 1, 4, 16; seed 0) and two references of
``--ref-spp / 2`` samples each (seeds 1001 and 1002); files already there are kept. Without
``--render`` the set is scored (missing files are an error): every registered method the file's
buffers allow, OIDN colour only and OIDN with albedo + normal, each on every noisy file, against
the mean of the two references. Columns: relMSE, PSNR of the tonemapped images, mean LDR-FLIP
of the tonemapped images (when ``flip-evaluator`` is installed), denoise time (median of
``--repeats`` runs, compile time apart). ``ref_floor`` is the reference's own relMSE, estimated
as relMSE(ref_a, ref_b) / 4 (the mean of two references has half the variance of one, and
relMSE(a, b) counts the variance of both): errors near it cannot be ranked. Writes
``cross_renderer.md``, ``.csv`` and ``cross_renderer.png`` (images of a few files) and prints,
per file, our default method's and our best method's relMSE over OIDN+aux's and the default's
over the best classical filter's.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from studies import common, xr_scenes

ROOT = Path(__file__).resolve().parent.parent
CACHE = ROOT / "out" / "cross_renderer"
RENDERERS = {"mitsuba": "studies.render_mitsuba", "cycles": "studies.render_cycles"}
REF_SEEDS = (1001, 1002)


def noisy_path(cache, renderer, scene, size, spp) -> Path:
    return Path(cache) / renderer / f"{scene}_{size}px_{spp}spp.exr"


def reference_paths(cache, renderer, scene, size, ref_spp) -> list[Path]:
    return [Path(cache) / renderer / f"{scene}_{size}px_ref{ref_spp // 2}spp_s{s}.exr"
            for s in REF_SEEDS]


def render_jobs(cache, scenes, size, spps, ref_spp) -> list[tuple]:
    """(renderer, scene, path, spp, seed, is_reference) of every file of the set."""
    jobs = []
    for renderer in RENDERERS:
        for scene in scenes:
            for spp in spps:
                jobs.append((renderer, scene, noisy_path(cache, renderer, scene, size, spp),
                             spp, 0, False))
            for path, seed in zip(reference_paths(cache, renderer, scene, size, ref_spp),
                                  REF_SEEDS):
                jobs.append((renderer, scene, path, ref_spp // 2, seed, True))
    return jobs


def render_set(cache, scenes, size, spps, ref_spp) -> float:
    """Render the missing files of the set (each render in a fresh renderer process);
    returns the seconds spent."""
    import os
    import time

    from jaxdenoise.progress import Progress

    assets = Path(cache) / "assets"
    xr_scenes.write_assets(assets)
    todo = [j for j in render_jobs(cache, scenes, size, spps, ref_spp) if not j[2].is_file()]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    start = time.perf_counter()
    with Progress(sum(j[3] for j in todo) or 1, "render (samples per pixel)", delay=0) as bar:
        for renderer, scene, path, spp, seed, is_ref in todo:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name("partial_" + path.name)
            cmd = [sys.executable, "-m", RENDERERS[renderer], scene, str(tmp), "--spp", str(spp),
                   "--size", str(size), "--seed", str(seed), "--assets", str(assets)]
            if is_ref and renderer == "mitsuba":
                cmd.append("--reference")
            done = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if done.returncode != 0 or not tmp.is_file():
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-3000:]}")
            tmp.rename(path)
            bar.update(spp, file=path.name)
    return time.perf_counter() - start


def main(argv=None):
    p = common.parser(__doc__)
    p.add_argument("--render", action="store_true", help="make the set (missing files only)")
    p.add_argument("--scenes", nargs="+", default=list(xr_scenes.SCENES))
    p.add_argument("--size", type=int, default=192, help="image side (default %(default)s)")
    p.add_argument("--spp", type=int, nargs="+", default=[1, 4, 16])
    p.add_argument("--ref-spp", type=int, default=4096,
                   help="reference samples per pixel, split over two seeds (default %(default)s)")
    p.add_argument("--set", type=Path, default=CACHE, help="render folder (default %(default)s)")
    a = p.parse_args(argv)
    if a.quick:
        a.scenes, a.size, a.spp, a.ref_spp, a.repeats = a.scenes[:1], 16, [2], 16, 1
    if a.render:
        seconds = render_set(a.set, a.scenes, a.size, a.spp, a.ref_spp)
        print(f"rendered in {seconds:.0f} s into {a.set}")
        return None
    return score(a)


if __name__ == "__main__":
    main()
