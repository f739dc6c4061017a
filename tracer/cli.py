"""The ``tracer`` command: ``tracer render SCENE ...`` and ``tracer scenes``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .many_lights import STRATEGIES as LIGHT_STRATEGIES
from .many_lights import new_restir
from .exr import sequence_path
from .gi_paths import GI_MODES
from .restir_gi import new_restir_gi
from .pipelines import Pipelines
from .render import check_writable, render, validate_args
from .samples import MAX_SAMPLES, check_samples, samples_path
from .scenes import get_scene, scene_names


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tracer", description="Wavefront path tracer (numpy + embreex) "
                                "writing colour and every denoising AOV to OpenEXR.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("render", help="render a built-in scene to EXR",
                       description="Render a built-in scene; the EXR holds R,G,B, direct/indirect, "
                       "albedo, normal, depth, variances, motion, objectid and roughness.")
    r.add_argument("scene", help="built-in scene name (see `tracer scenes`)")
    r.add_argument("--spp", type=int, default=16, help="samples per pixel (default 16)")
    r.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    r.add_argument("--width", type=int, default=256, help="image width in pixels (default 256)")
    r.add_argument("--height", type=int, default=256, help="image height in pixels (default 256)")
    r.add_argument("--max-depth", type=int, default=5,
                   help="max path vertices as in Mitsuba: 1 = emitters only, 2 = direct light, "
                   "-1 = unbounded (default 5)")
    r.add_argument("--rr-depth", type=int, default=5,
                   help="vertex from which Russian roulette starts, as in Mitsuba (default 5)")
    r.add_argument("--frames", type=int, default=1,
                   help="render N frames of the scene's camera path; the frame number is "
                   "inserted before .exr (out_0000.exr, ...) when N > 1 (default 1)")
    r.add_argument("--frame", type=int, default=0, help="first frame of the camera path (default 0)")
    r.add_argument("--lights", choices=LIGHT_STRATEGIES, default="power",
                   help="light sampling at the first vertex: uniform or power selection (NEE "
                   "with MIS), ris (32 candidates, resampled) or restir (ReSTIR DI, reservoirs "
                   "reused across pixels and across the frames of --frames) (default power)")
    r.add_argument("--gi", choices=GI_MODES, default="path",
                   help="indirect light at the first vertex: path (path tracing) or restir "
                   "(ReSTIR GI: the first bounce resampled across pixels and the frames of "
                   "--frames) (default path)")
    r.add_argument("--gi-biased", action="store_true",
                   help="with --gi restir: its biased form (neighbours combined without "
                   "visibility rays; cheaper, with a few percent of bias: "
                   "studies/results/restir_gi.md) instead of the unbiased one")
    r.add_argument("--jitter", action="store_true",
                   help="offset frame k's camera by the sub-pixel Halton (2, 3) jitter of index "
                   "k + 1, centred, for temporal anti-aliasing; written to the header as "
                   "jitter_x, jitter_y (pixels); motion vectors stay un-jittered (default off)")
    r.add_argument("--samples", action="store_true",
                   help="also write every sample's radiance and first-hit AOVs to NAME.samples.exr "
                   "beside NAME.exr, as channels s0.R, s0.G, ..., s1.R, ... (see the README); "
                   f"refused above {MAX_SAMPLES} samples (width x height x spp) (default off)")
    r.add_argument("--out", "-o", required=True, help="output .exr path")
    r.add_argument("--quiet", "-q", action="store_true", help="no progress bar or summary")
    sub.add_parser("scenes", help="list the built-in scenes")
    return p


def _outputs(out: str, first: int, frames: int) -> list[Path]:
    path = Path(out)
    if frames == 1:
        return [path]
    return [sequence_path(path, first + i) for i in range(frames)]


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "scenes":
        for name, desc in scene_names().items():
            print(f"{name:12s} {desc}")
        return 0
    try:  # every argument is checked before any tracing starts
        validate_args(args.scene, args.spp, args.width, args.height, args.max_depth,
                      args.rr_depth, args.frame, args.seed)
        if args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        if args.gi_biased and args.gi != "restir":
            raise ValueError("--gi-biased needs --gi restir")
        if args.samples:
            check_samples(args.width, args.height, args.spp)
        outputs = _outputs(args.out, args.frame, args.frames)
        for path in outputs:
            check_writable(path)
    except ValueError as exc:
        print(f"tracer: error: {exc}", file=sys.stderr)
        return 2
    restir = new_restir(args.width, args.height, args.spp) if args.lights == "restir" else None
    restir_gi = (new_restir_gi(args.width, args.height, args.spp, unbiased=not args.gi_biased)
                 if args.gi == "restir" else None)
    scene = get_scene(args.scene)
    with Pipelines(scene) as pool:  # forked at the first frame, reused by the others
        for i, path in enumerate(outputs):
            r = render(scene, spp=args.spp, seed=args.seed, width=args.width,
                       height=args.height, max_depth=args.max_depth, rr_depth=args.rr_depth,
                       frame=args.frame + i, quiet=args.quiet, lights=args.lights,
                       restir=restir, jitter=args.jitter, pool=pool, gi=args.gi,
                       restir_gi=restir_gi, samples=args.samples)
            r.write(path)
            if not args.quiet:
                also = f" and {samples_path(path)}" if args.samples else ""
                print(f"wrote {path}{also} ({args.width}x{args.height}, {args.spp} spp, "
                      f"{r.stats['seconds']:.2f} s, {r.stats['samples_per_s'] / 1e6:.2f} M "
                      "samples/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
