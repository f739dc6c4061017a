"""Model selection: model only what a scene requires.

Candidates are fitted from the simplest to the richest and scored on held-out pairs:

1. guides, at the 'global' parameterisation, by greedy forward selection: start with every
   guide factor switched off (``GUIDE_OFF``: the value that makes its edge-stopping weight 1),
   then repeatedly switch on the one whose fit lowers the held-out loss most, until all are on;
2. parameterisations, richer than 'global', with the guides of the best set so far.

The kept model is the one with the fewest parameters whose held-out loss is within ``tol``
(relative) of the best candidate's. Every candidate's parameter count and held-out loss is
reported.
"""

from __future__ import annotations

import dataclasses
import math

from .core import FitResult, fit, resolve

# Guide parameter -> (guide it reads, value that switches its factor off). Gaussians
# exp(-d^2/2s^2) (and SVGF's exp(-d/(s g))) vanish as s -> inf; the normal weight
# max(0, n_p.n_q)^sigma_n vanishes at sigma_n = 0.
GUIDE_OFF = {
    "sigma_color": ("color", 1e6),
    "sigma_l": ("color/variance", 1e6),
    "sigma_n": ("normal", 0.0),
    "sigma_depth": ("depth", 1e6),
    "sigma_z": ("depth", 1e6),
    "sigma_albedo": ("albedo", 1e6),
    "sigma_roughness": ("roughness", 1e6),
}


@dataclasses.dataclass
class Selection:
    """The kept candidate and the table of all candidates (dicts with guides, kind, n_params,
    train_loss, held_out_loss, and the FitResult)."""

    kept: dict
    candidates: list
    tol: float

    def table(self) -> str:
        """Markdown table: guides, parameterisation, parameter count, train and held-out loss."""
        lines = ["| guides on | parameterisation | params | train loss | held-out loss | kept |",
                 "|---|---|---|---|---|---|"]
        for c in self.candidates:
            lines.append(f"| {', '.join(c['guides']) or '(none)'} | {c['kind']} | "
                         f"{c['n_params']} | {c['train_loss']:.5g} | {c['held_out_loss']:.5g} | "
                         f"{'yes' if c is self.kept else ''} |")
        return "\n".join(lines)


def select_model(method, frames, references, held_frames, held_references, *,
                 kinds=("global", "per_level", "tiles"), guides=None, tol: float = 0.02,
                 **fit_kw) -> Selection:
    """Fit candidates of ``method`` from simplest to richest; keep the simplest within ``tol``.

    Args:
      method: a Denoiser or a method name.
      frames, references: training pairs; held_frames, held_references: the scoring pairs.
      kinds: parameterisations to try after the guide search (starting with 'global').
      guides: the guide parameters to search over (default: those of the method found in
        GUIDE_OFF); the method's other parameters are always fitted.
      tol: relative tolerance on the held-out loss.
      fit_kw: passed to ``fit`` (solver, loss, max_steps, ...).
    """
    name, _, start, _ = resolve(method)
    guides = [g for g in start if g in GUIDE_OFF] if guides is None else list(guides)
    candidates = []

    def run(on, kind):
        fixed = {g: GUIDE_OFF[g][1] for g in guides if g not in on}
        res: FitResult = fit(method, frames, references, parameterisation=kind, fixed=fixed,
                             held_out=(held_frames, held_references), **fit_kw)
        c = dict(guides=tuple(sorted(on)), kind=kind, n_params=res.report["n_params"],
                 train_loss=res.report["train_loss"], held_out_loss=res.report["held_out_loss"],
                 result=res)
        candidates.append(c)
        return c

    on: list[str] = []
    best = run(on, "global")
    while len(on) < len(guides):
        trial = [run(on + [g], "global") for g in guides if g not in on]
        step = min(trial, key=lambda c: c["held_out_loss"])
        on = list(step["guides"])
        best = min(best, step, key=lambda c: c["held_out_loss"])
    chosen = list(best["guides"])
    for kind in kinds:
        if kind != "global":
            run(chosen, kind)
    finite = [c for c in candidates if math.isfinite(c["held_out_loss"])]
    lowest = min(c["held_out_loss"] for c in finite)
    within = [c for c in finite if c["held_out_loss"] <= lowest * (1 + tol)]
    kept = min(within, key=lambda c: (c["n_params"], c["held_out_loss"]))
    return Selection(kept, candidates, tol)
