"""Row bands: the weighted sums of ``core`` visit the image a band of rows at a time.

Every pass over the taps reads a dozen or more planes per tap (guides at p and q, the image,
the accumulators). On a whole 512x512 frame these stream from L3 cache and the filter is bound
by that bandwidth; a band of a few rows with its halo stays in the core's L2 cache across all of
its taps. Arrays are named: a name starting with ``_hwc`` is (H, W, C), every other array is
planes (.., H, W) (``spatial_axes``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def take(a, start, size, axis):
    if isinstance(start, int):
        return lax.slice_in_dim(a, start, start + size, axis=axis)
    return lax.dynamic_slice_in_dim(a, start, size, axis=axis)


def slice_add(a, start, val, axis):
    """a with val added at [start, start + len) along axis (the transpose of take)."""
    cur = take(a, start, val.shape[axis], axis)
    return lax.dynamic_update_slice_in_dim(a, cur + val, start, axis)


def row_axis(name, ndim):
    return 0 if name.startswith("_hwc") else ndim - 2


def spatial_axes(name, a):
    """(row axis, column axis) of a padded array: names starting with ``_hwc`` are (H, W, C)
    (the accumulated image), all others planes (.., H, W)."""
    r = row_axis(name, a.ndim)
    return r, r + 1


def band_layout(h, pad_rows, rows=None, reverse=False):
    """(rows per band, number of bands) for an image of h rows whose taps reach ``pad_rows``
    rows up and down. Forward: 64 rows, or the halo if it is larger; reverse (``reverse``): 32
    rows, or twice the halo if that is larger.

    On an idle machine (512x512, joint bilateral with colour, normal and depth, median wall
    time, all variants interleaved in one process) 64-row bands against the whole frame: r2
    forward 29.6 against 34.0 ms, r2 gradient 171 against 234 ms, r10 forward 325 against 433
    ms. Smaller bands use less CPU time (8 rows: r2 forward 42.6 against 56.3 ms CPU) but XLA:CPU
    runs their small fusions on one thread, so they took longer (38 ms); 128 rows was slower
    than 64 at r10 (380 ms). The reverse pass keeps more planes per tap (its accumulators), and
    32-row bands made the r2 gradient faster than 64-row ones in three A/B runs (117 against
    127, 126 against 138, 146 against 163 ms; forward passes unchanged); with the 32-row halo
    of 5 a-trous levels, 32-row bands were slower (gradient 517 against 476 ms), hence twice the
    halo there."""
    rows = min(rows or (max(32, 2 * pad_rows) if reverse else max(64, pad_rows)), h)
    return rows, -(-h // rows)


def grow_rows(name, a, extra):
    """a with ``extra`` zero rows appended (scalars unchanged)."""
    if extra == 0 or jnp.ndim(a) < 2:
        return a
    pads = [(0, 0)] * a.ndim
    pads[row_axis(name, a.ndim)] = (0, extra)
    return jnp.pad(a, pads)


def over_bands(rows_per_band, count, pad_rows, body, halo, rows):
    """Run ``body(halo_band, rows_band) -> (outs, scat)`` over ``count`` bands of
    ``rows_per_band`` rows, in a ``lax.fori_loop``.

    ``halo``: name -> array padded by ``pad_rows`` rows on each side, given to the body with the
    band's halo; ``rows``: name -> array of rows_per_band * count rows, or a scalar (passed as
    is). The body returns ``outs`` (name -> a band's rows, placed at the band) and ``scat`` (name
    -> a band's rows with halo, added at the band: overlapping halos accumulate). Row axes
    follow ``spatial_axes``. Returns (outs, scat) over the whole height."""
    r = rows_per_band

    def take_band(d, start, size):
        return {n: a if jnp.ndim(a) < 2 else
                lax.dynamic_slice_in_dim(a, start, size, row_axis(n, a.ndim))
                for n, a in d.items()}

    band = lambda i: body(take_band(halo, i * r, r + 2 * pad_rows), take_band(rows, i * r, r))
    outs_t, scat_t = jax.eval_shape(band, 0)

    def zeros(name, t, n):  # zeros like a band's result, with n rows
        shape = list(t.shape)
        shape[row_axis(name, len(shape))] = n
        return jnp.zeros(shape, t.dtype)

    def step(i, carry):
        outs, scat = carry
        ob, sb = band(i)
        outs = {n: lax.dynamic_update_slice_in_dim(a, ob[n], i * r, row_axis(n, a.ndim))
                for n, a in outs.items()}
        scat = {n: slice_add(a, i * r, sb[n], row_axis(n, a.ndim)) for n, a in scat.items()}
        return outs, scat

    init = ({n: zeros(n, t, r * count) for n, t in outs_t.items()},
            {n: zeros(n, t, r * count + 2 * pad_rows) for n, t in scat_t.items()})
    return lax.fori_loop(0, count, step, init) if count > 1 else step(0, init)


def banded(h, pad_rows, band_rows, halo, rows, body, reverse=False):
    """``over_bands`` on arrays of the image's height h (``halo`` padded by ``pad_rows``): rows
    appended to fill the last band, results cropped back to h rows (outs) and h + 2 pad_rows
    (scat). ``band_rows``: rows per band, or None to choose from the padding and the pass
    (``band_layout``)."""
    r, count = band_layout(h, pad_rows, band_rows, reverse)
    extra = r * count - h
    grow = lambda d: {n: grow_rows(n, a, extra) for n, a in d.items()}
    outs, scat = over_bands(r, count, pad_rows, body, grow(halo), grow(rows))
    crop = lambda d, n: {k: lax.slice_in_dim(a, 0, n, axis=row_axis(k, a.ndim))
                         for k, a in d.items()}
    return crop(outs, h), crop(scat, h + 2 * pad_rows)
