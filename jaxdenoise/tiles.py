"""Denoising a large frame tile by tile, in the memory of one tile, with the whole frame's result.

A denoiser's output at a pixel depends only on the inputs within its ``reach``
(``Denoiser.reach``, derived from its static configuration). The frame is cut into tiles of
``tile`` x ``tile`` output pixels; each tile is denoised from a *window* that adds a halo of
``reach`` pixels on every side, and only the tile's own pixels are kept. Windows are never
padded: each filter has its own border rule (taps outside the image weigh 0 and the rest is
renormalised, edge-clamped statistics, zero-padded convolutions, one-sided differences), which
no padding of a window reproduces. A window that would cross the image border is shifted back
inside instead (overlapping its neighbour), so that it sees the true border there. Every window
has one shape, min(side, tile + 2 halo) per axis, so the denoiser compiles once:

    out = denoise_tiled(denoiser, frame, tile=256)       # Denoised of numpy (H, W, C) arrays

``map_tiles`` is the mechanism for any local function of a frame (the variance estimate of
``api.complete`` goes through it too). A denoiser whose reach is None (a frame-wide statistic)
is not tiled.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .denoiser import Denoiser
from .frame import Frame
from .progress import Progress
from .xla import jit

__all__ = ["TILE", "AUTO_PIXELS", "TileError", "Window", "Plan", "layout", "crop", "crop_maps",
           "map_tiles", "plan", "denoise_tiled", "compiled_call"]

TILE = 256                    # output pixels per tile side, by default
AUTO_PIXELS = 1024 * 1024     # frames of more pixels are tiled unless told otherwise


class TileError(ValueError):
    """A tiling that cannot give the whole frame's result: the message says why."""


class Window(NamedTuple):
    """One tile: output rows [y0, y1) and columns [x0, x1), read from the window of
    ``size`` (h, w) whose top-left pixel is (wy, wx)."""

    y0: int
    y1: int
    x0: int
    x1: int
    wy: int
    wx: int
    size: tuple[int, int]


class Plan(NamedTuple):
    """How a frame is tiled: ``tile`` output pixels per side, ``halo`` pixels around, the
    windows' ``size`` (h, w) and their ``count``."""

    tile: int
    halo: int
    size: tuple[int, int]
    count: int

    def describe(self) -> str:
        return (f"{self.count} tiles of {self.tile}x{self.tile} (+{self.halo} px halo: "
                f"windows {self.size[1]}x{self.size[0]})")


def _round_up(v: int, align: int) -> int:
    return -(-v // align) * align


def _axis(n: int, tile: int, halo: int, align: int = 1
          ) -> tuple[int, list[tuple[int, int, int]]]:
    """(window length, [(start, stop, window start)]) along an axis of n pixels.

    A window starts ``halo`` before its tile, clamped to [0, n - size]: where clamped, the
    window's side at the border is the image's own, and the other side still has the full
    halo (the window is 2 halo longer than the tile). ``align``: every window starts at a
    multiple of it (tile and halo are rounded up to multiples, and the window lengthened
    until n - size is one too), for denoisers whose result depends on a grid of that period
    from the frame's corner (``Denoiser.align``: a net's pooling)."""
    tile, halo = _round_up(tile, align), _round_up(halo, align)
    size = tile + 2 * halo
    size = min(n, size + (n - size) % align)
    return size, [(a, min(a + tile, n), min(max(a - halo, 0), n - size))
                  for a in range(0, n, tile)]


def layout(shape: tuple[int, int], tile: int, halo: int, align: int = 1) -> list[Window]:
    """The windows of an (H, W) frame, row by row (``align``: ``_axis``)."""
    if tile < 1 or halo < 0:
        raise TileError(f"tile must be >= 1 and halo >= 0, got tile {tile}, halo {halo}")
    if align < 1:
        raise TileError(f"a denoiser's align must be >= 1, got {align}")
    sy, rows = _axis(shape[0], tile, halo, align)
    sx, cols = _axis(shape[1], tile, halo, align)
    return [Window(y0, y1, x0, x1, wy, wx, (sy, sx))
            for y0, y1, wy in rows for x0, x1, wx in cols]


def crop(frame: Frame, win: Window) -> Frame:
    """The window of every (H, W, C) and (H, W, S, C) buffer of ``frame`` (numpy views; the
    jitter as it is)."""
    (h, w), (wy, wx) = win.size, (win.wy, win.wx)
    cut = lambda a: (a if a is None or np.ndim(a) not in (3, 4)
                     else np.asarray(a)[wy:wy + h, wx:wx + w])
    return Frame(*(cut(a) for a in frame))


def crop_maps(denoiser: Denoiser, win: Window, shape: tuple[int, int]) -> Denoiser:
    """``denoiser`` with its per-pixel parameter maps ((.., H, W) for a frame of ``shape``)
    cut to the window; scalars and per-level vectors as they are."""
    (h, w), (wy, wx) = win.size, (win.wy, win.wx)
    maps = {k: v[..., wy:wy + h, wx:wx + w] for k, v in denoiser.parameters().items()
            if np.ndim(v) >= 2 and tuple(np.shape(v)[-2:]) == tuple(shape)}
    return denoiser.replace_parameters(**maps) if maps else denoiser


def map_tiles(fn: Callable, frame: Frame, *, halo: int, tile: int = TILE, desc: str = "tiles",
              quiet: bool = True, align: int = 1):
    """``fn(window_frame, window)`` on every window, stitched: the pytree of (H, W, C) numpy
    arrays that ``fn`` gives on the whole frame, when its output at a pixel depends only on
    the inputs within ``halo`` pixels. ``fn`` returns a pytree of (h, w, C) arrays (None
    leaves stay None); a progress bar counts the tiles (shown after a second)."""
    shape = tuple(frame.shape)
    windows = layout(shape, tile, halo, align)
    out = None
    with Progress(len(windows), desc, quiet=quiet) as bar:
        for win in windows:
            res = jax.tree.map(np.asarray, fn(crop(frame, win), win))
            if out is None:
                out = jax.tree.map(lambda a: np.empty(shape + a.shape[2:], a.dtype), res)

            def put(o, a, win=win):
                o[win.y0:win.y1, win.x0:win.x1] = a[win.y0 - win.wy:win.y1 - win.wy,
                                                    win.x0 - win.wx:win.x1 - win.wx]

            jax.tree.map(put, out, res)
            bar.update()
    return out


@jit
def compiled_call(denoiser: Denoiser, frame: Frame):
    """``denoiser(frame)``, compiled once per denoiser structure and frame shape."""
    return denoiser(frame)


def plan(denoiser: Denoiser, shape: tuple[int, int], tile: Optional[int] = None
         ) -> tuple[Optional[Plan], str]:
    """(Plan, or None for one call on the whole frame; a line saying which and why).

    ``tile``: None tiles frames of more than ``AUTO_PIXELS`` pixels with ``TILE``-pixel
    tiles; 0 never tiles; N tiles with N-pixel tiles. A frame that one window covers, and a
    denoiser without a reach, are not tiled."""
    pixels = shape[0] * shape[1]
    if tile == 0:
        return None, "untiled (tiling off)"
    if tile is None:
        if pixels <= AUTO_PIXELS:
            return None, f"untiled ({pixels} pixels, tiles above {AUTO_PIXELS})"
        tile = TILE
    if denoiser.reach is None:
        return None, f"untiled ({type(denoiser).__name__} reads the whole frame: no tiles)"
    windows = layout(shape, tile, denoiser.reach, denoiser.align)
    if windows[0].size == tuple(shape):
        return None, f"untiled (a {tile}-pixel tile and its halo cover the frame)"
    a = denoiser.align  # the tile and halo as ``_axis`` rounds them for the windows
    p = Plan(_round_up(tile, a), _round_up(denoiser.reach, a), windows[0].size, len(windows))
    return p, f"tiled: {p.describe()}"


def denoise_tiled(denoiser: Denoiser, frame: Frame, tile: int = TILE, *,
                  halo: Optional[int] = None, quiet: bool = True, call: Callable = compiled_call):
    """``denoiser(frame)`` by tiles (module note): a ``Denoised`` of numpy arrays, equal to the
    untiled result up to float32 rounding. ``halo``: the denoiser's reach unless given
    (smaller halos give seams: for tests). ``call(denoiser, frame)``: the compiled call."""
    halo = denoiser.reach if halo is None else halo
    if halo is None:
        raise TileError(f"{type(denoiser).__name__} has no reach (it reads the whole frame), "
                        "so tiles would not give its result")
    shape = tuple(frame.shape)

    def one(window_frame, win):
        return call(crop_maps(denoiser, win, shape), jax.tree.map(jnp.asarray, window_frame))

    return map_tiles(one, frame, halo=halo, tile=tile, desc="denoise tiles", quiet=quiet,
                     align=denoiser.align)
