"""``jaxdenoise fit``: fit a method's parameters on (noisy, reference) pairs and save them.

Inputs are EXR pairs (``--pair NOISY.exr REF.exr``, repeatable) or a built-in scene rendered
here (``--scene cornell --spp 4 --seeds 0 1``, reference at ``--ref-spp`` with its own seed).
The fitted denoiser goes to a denoiser file (``.jdn``, ``jaxdenoise.save``) that
``jaxdenoise denoise --params`` and ``jaxdenoise.load`` read, with the fit's report in its
header; the report (iterations, time, loss history, train and held-out loss) also goes to
``--report`` and the terminal.
"""

from __future__ import annotations

import json



def register(subparsers) -> None:
    """Add the ``fit`` subcommand to the CLI's subparsers."""
    from .fit import KINDS, LOSSES, SOLVERS

    p = subparsers.add_parser(
        "fit", help="fit a method's parameters to (noisy, reference) pairs",
        description="Fit the parameters of a denoising method by least squares (jaxopt or "
        "optimistix) on EXR pairs or on renders of a built-in scene, and save them for "
        "`jaxdenoise denoise --params`.")
    src = p.add_argument_group("inputs (EXR pairs, or a built-in scene)")
    src.add_argument("--pair", nargs=2, action="append", metavar=("NOISY.exr", "REF.exr"),
                     help="a training pair (repeatable)")
    src.add_argument("--held-out", nargs=2, action="append", metavar=("NOISY.exr", "REF.exr"),
                     help="a pair scored after the fit, not fitted on (repeatable)")
    src.add_argument("--scene", help="built-in scene to render (see `tracer scenes`)")
    src.add_argument("--spp", type=int, default=4, help="samples per pixel of the noisy renders")
    src.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds of the training renders")
    src.add_argument("--held-out-seeds", type=int, nargs="*", default=[], metavar="SEED",
                     help="seeds of held-out renders")
    src.add_argument("--ref-spp", type=int, default=256, help="samples per pixel of the reference")
    src.add_argument("--size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    f = p.add_argument_group("fit")
    f.add_argument("--method", default="joint_bilateral", help="method whose parameters to fit")
    f.add_argument("--parameterisation", default="global", choices=KINDS)
    f.add_argument("--solver", default="lbfgs", choices=list(SOLVERS))
    f.add_argument("--loss", default="relmse", choices=LOSSES)
    f.add_argument("--max-steps", type=int, default=100)
    f.add_argument("--tol", type=float, default=1e-6)
    f.add_argument("--tiles", type=int, nargs=2, default=(4, 4), metavar=("TY", "TX"))
    f.add_argument("--smoothness", type=float, default=1e-2, help="penalty of 'pixel' maps")
    f.add_argument("--select", action="store_true", help="model selection: fit guides and "
                   "parameterisations from simplest to richest, keep the simplest within "
                   "--select-tol of the best held-out loss (needs held-out inputs)")
    f.add_argument("--select-tol", type=float, default=0.02)
    p.add_argument("-o", "--output", default="fitted.jdn", metavar="FILE.jdn",
                   help="the fitted denoiser (default fitted.jdn)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--report", metavar="FILE.json", help="also write the full report")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(run=run)


def _pairs(pairs):
    from .frame import frame_from_channels
    from .io import read_exr
    from .readers import read_frame

    frames, refs = [], []
    for noisy, ref in pairs:
        frames.append(read_frame(noisy).frame)
        refs.append(frame_from_channels(read_exr(ref)[0]).color)
    return frames, refs


def _renders(scene, spp, seeds, ref_spp, size):
    import tracer
    from .frame import frame_from_render

    h, w = size
    frames = [frame_from_render(tracer.render(scene, spp=spp, seed=s, width=w, height=h))
              for s in seeds]
    from tracer.cache import REFERENCE_SEED

    ref = tracer.render(scene, spp=ref_spp, seed=REFERENCE_SEED, width=w,
                        height=h).buffers["color"]
    return frames, [ref] * len(frames)


def run(args) -> int:
    from . import fit as F
    from . import registry
    from .cli_common import CliError, check_outputs
    from .io import atomic_write_text
    from .store import to_jsonable

    if bool(args.pair) == bool(args.scene):
        raise CliError("give training inputs either as --pair NOISY.exr REF.exr or as --scene")
    inputs = [p for pair in (args.pair or []) + (args.held_out or []) for p in pair]
    check_outputs((args.output, args.report), inputs, args.force)
    if args.scene:
        import tracer
        if args.scene not in tracer.scenes():
            raise CliError(f"unknown scene {args.scene!r}; known: {', '.join(tracer.scenes())}")
        frames, refs = _renders(args.scene, args.spp, args.seeds, args.ref_spp, args.size)
        held = _renders(args.scene, args.spp, args.held_out_seeds, args.ref_spp, args.size) \
            if args.held_out_seeds else None
    else:
        frames, refs = _pairs(args.pair)
        held = _pairs(args.held_out) if args.held_out else None
    kw = dict(solver=args.solver, loss=args.loss, max_steps=args.max_steps, tol=args.tol,
              tiles=tuple(args.tiles), smoothness=args.smoothness, quiet=args.quiet)
    try:
        if args.select:
            if held is None:
                raise CliError("--select needs held-out inputs (--held-out or --held-out-seeds)")
            sel = F.select_model(args.method, frames, refs, *held, tol=args.select_tol, **kw)
            result = sel.kept["result"]
            report = dict(result.report, selection=[{k: v for k, v in c.items() if k != "result"}
                                                    for c in sel.candidates])
            if not args.quiet:
                print(sel.table())
        else:
            result = F.fit(args.method, frames, refs, parameterisation=args.parameterisation,
                           held_out=held, **kw)
            report = result.report
    except ValueError as exc:  # unknown method, bad bounds... named by fit
        raise CliError(str(exc).strip('"')) from None
    out = registry.save(args.output, result.denoiser, {"report": report})
    if args.report:
        atomic_write_text(args.report, json.dumps(to_jsonable(report), indent=1))
    if not args.quiet:
        r = report
        held_txt = (f", held-out {r['held_out_initial_loss']:.5g} -> {r['held_out_loss']:.5g}"
                    if r["held_out_loss"] is not None else "")
        print(f"{r['method']} ({r['parameterisation']}, {r['solver']}): {r['iterations']} "
              f"iterations, {r['time_s']:.1f} s, {r['message']}; {r['loss']} train "
              f"{r['initial_loss']:.5g} -> {r['train_loss']:.5g}{held_txt}")
        print(f"wrote {out}")
    return 0
