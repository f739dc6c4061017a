"""PNG of the parameters a model predicts, next to the image: where it blurs, and where not."""

from __future__ import annotations

from typing import Optional

import numpy as np

from jaxdenoise.frame import Frame
from jaxdenoise.mlp import model as M

__all__ = ["parameter_tiles", "write_parameter_png"]


def _grey(p: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """(H, W) positive map -> (H, W, 3) uint8, log scale stretched to its own min..max."""
    lp = np.log10(np.maximum(p, 1e-30))
    lo, hi = float(lp.min()), float(lp.max())
    t = (lp - lo) / (hi - lo) if hi > lo else np.zeros_like(lp)
    g = np.round(255 * t).astype(np.uint8)
    return np.repeat(g[..., None], 3, -1), (10 ** lo, 10 ** hi)


def parameter_tiles(model: M.MLP, frame: Frame, spp: Optional[float] = None
                    ) -> tuple[list[np.ndarray], list[str]]:
    """Tiles (each (H, W, 3) uint8): noisy colour, denoised colour, then one log-scaled grey map
    per predicted parameter (per level for à-trous); and a caption per tile with its range."""
    from jaxdenoise.tonemap import to_png8
    params = M.predict_params(model, frame, spp)
    out = model.filter_with(params)(frame).color
    tiles, caps = [to_png8(np.asarray(frame.color)), to_png8(np.asarray(out))], ["noisy",
                                                                             type(model.filter).__name__]
    for name in model.config.params:
        maps = np.asarray(params[name])
        for lvl, m in enumerate(maps if maps.ndim == 3 else maps[None]):
            g, (lo, hi) = _grey(m)
            tiles.append(g)
            caps.append(f"{name}{f'[{lvl}]' if maps.ndim == 3 else ''}: {lo:.3g}..{hi:.3g} "
                        "(log grey)")
    return tiles, caps


def write_parameter_png(path, model: M.MLP, frame: Frame, spp: Optional[float] = None
                        ) -> list[str]:
    """Write the labelled tiles (``jaxdenoise.compose``) to ``path``; returns the captions."""
    from jaxdenoise.compose import compose
    from jaxdenoise.io import write_png
    tiles, caps = parameter_tiles(model, frame, spp)
    labels = [[c.split(": ")[0], c.split(": ")[1].split(" ")[0]] if ": " in c else [c]
              for c in caps]
    write_png(path, compose(list(zip(labels, tiles)), columns=3))
    return caps
