"""Row bands: the weighted sums of ``core`` visit the image a band of rows at a time.

Every pass over the taps reads a dozen or more planes per tap (guides at p and q, the image,
the accumulators). On a whole 512x512 frame these stream from L3 cache and the filter is bound
by that bandwidth; a band of a few rows with its halo stays in the core's L2 cache across all of
its taps. Arrays are named: a name starting with ``_hwc`` is (H, W, C), every other array is
planes (.., H, W) (``spatial_axes``).
"""

from __future__ import annotations

from typing import NamedTuple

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


def spatial_axes(name, a):
    """(row axis, column axis) of a padded array: names starting with ``_hwc`` are (H, W, C)
    (the accumulated image), all others planes (.., H, W)."""
    return (0, 1) if name.startswith("_hwc") else (a.ndim - 2, a.ndim - 1)


class Bands(NamedTuple):
    """The image is processed in bands of ``rows`` rows, ``parts`` bands at a time.

    Banded, the joint bilateral filter (colour, normal, depth) took 1.3-1.7x less CPU time per
    512x512 frame than on the whole frame (r2 forward 43 -> 31 ms, r2 gradient 407 -> 235 ms, r10
    forward 776 -> 470 ms; A/B interleaved in one process on a loaded machine, /tmp/ab.py of
    session 3). With ``parts`` > 1 the bands come from ``parts`` equal slabs of the image, as one
    batched computation, which XLA:CPU can split over its threads (it runs a single small band
    on one). Rows beyond the image (to fill the last band) are zero padding."""

    parts: int
    rows: int
    count: int  # bands per part

    @property
    def height(self):
        return self.parts * self.rows * self.count


BAND_PARTS = 1  # bands computed at a time (``Bands``)


def band_layout(h, pad_rows, rows=None, parts=None):
    """Bands for an image of h rows whose taps reach ``pad_rows`` rows up and down: at least 8
    rows (a smaller band's halo would be read more often than its rows) and at least the
    halo."""
    rows = rows or max(8, pad_rows)
    parts = parts or BAND_PARTS
    parts = parts if h >= 2 * parts * rows else 1
    rows = min(rows, -(-h // parts))
    return Bands(parts, rows, -(-h // (parts * rows)))


def row_axis(name, ndim):
    return 0 if name.startswith("_hwc") else ndim - 2


def grow_rows(name, a, extra):
    """a with ``extra`` zero rows appended (scalars unchanged)."""
    if extra == 0 or jnp.ndim(a) < 2:
        return a
    pads = [(0, 0)] * a.ndim
    pads[row_axis(name, a.ndim)] = (0, extra)
    return jnp.pad(a, pads)


def over_bands(bands, pad_rows, body, halo, rows):
    """Run ``body(halo_band, rows_band) -> (outs, scat)`` over every band.

    ``halo``: name -> array padded by ``pad_rows`` rows on each side (``bands.height`` + 2
    pad_rows rows), given to the body with the band's halo; ``rows``: name -> array of
    ``bands.height`` rows, or a scalar (passed as is). The body returns ``outs`` (name -> a
    band's rows, placed at the band) and ``scat`` (name -> a band's rows with halo, added at
    the band: overlapping halos accumulate). Row axes follow ``spatial_axes``. Returns
    (outs, scat) over the whole (padded) height."""
    parts, r, count = bands
    slab = r * count

    def split(name, a, size):  # (.., parts * slab + .., ..) -> (parts, .., size, ..): static slices
        if jnp.ndim(a) < 2:
            return a
        ax = row_axis(name, a.ndim)
        if parts == 1:
            return lax.slice_in_dim(a, 0, size, axis=ax)[None]
        return jnp.stack([lax.slice_in_dim(a, k * slab, k * slab + size, axis=ax)
                          for k in range(parts)])

    halo_p = {n: split(n, a, slab + 2 * pad_rows) for n, a in halo.items()}
    rows_p = {n: split(n, a, slab) for n, a in rows.items()}
    axes = lambda d: {n: (0 if jnp.ndim(a) >= 2 else None) for n, a in d.items()}
    batched = jax.vmap(body, in_axes=(axes(halo), axes(rows)))

    def take(d, start, size):
        return {n: a if jnp.ndim(a) < 2 else
                lax.dynamic_slice_in_dim(a, start, size, row_axis(n, a.ndim - 1) + 1)
                for n, a in d.items()}

    def band(i):
        hb, rb = take(halo_p, i * r, r + 2 * pad_rows), take(rows_p, i * r, r)
        return batched(hb, rb)
    outs_t, scat_t = jax.eval_shape(band, 0)

    def resized(name, t, n):  # zeros like a batched band result, with n rows
        ax = row_axis(name, len(t.shape) - 1) + 1
        shape = list(t.shape)
        shape[ax] = n
        return jnp.zeros(shape, t.dtype), ax

    outs0 = {n: resized(n, t, slab) for n, t in outs_t.items()}
    scat0 = {n: resized(n, t, slab + 2 * pad_rows) for n, t in scat_t.items()}
    oax = {n: ax for n, (_, ax) in outs0.items()}
    sax = {n: ax for n, (_, ax) in scat0.items()}

    def step(i, carry):
        outs, scat = carry
        ob, sb = band(i)
        outs = {n: lax.dynamic_update_slice_in_dim(outs[n], ob[n], i * r, oax[n]) for n in outs}
        scat = {n: slice_add(scat[n], i * r, sb[n], sax[n]) for n in scat}
        return outs, scat

    init = ({n: z for n, (z, _) in outs0.items()}, {n: z for n, (z, _) in scat0.items()})
    outs, scat = lax.fori_loop(0, count, step, init) if count > 1 else step(0, init)

    def joined(a, ax):  # (parts, .., slab, ..) -> (.., parts * slab, ..)
        a = jnp.moveaxis(a, 0, ax - 1)
        return a.reshape(a.shape[:ax - 1] + (-1,) + a.shape[ax + 1:])

    outs = {n: joined(a, oax[n]) for n, a in outs.items()}
    total = {}
    for n, a in scat.items():  # overlap-add the parts' halos
        ax = sax[n]
        shape = list(a.shape[1:])
        shape[ax - 1] = bands.height + 2 * pad_rows
        acc = jnp.zeros(shape, a.dtype)
        for k in range(parts):
            acc = slice_add(acc, k * slab, a[k], ax - 1)
        total[n] = acc
    return outs, total

def banded(h, pad_rows, band_rows, halo, rows, body):
    """``over_bands`` on arrays of the image's height h (``halo`` padded by ``pad_rows``): rows
    appended to fill the last band, results cropped back to h rows (outs) and h + 2 pad_rows
    (scat). ``band_rows``: rows per band, or None to choose from the padding."""
    py = pad_rows
    bands = band_layout(h, py, band_rows)
    extra = bands.height - h
    grow = lambda d: {n: grow_rows(n, a, extra) for n, a in d.items()}
    outs, scat = over_bands(bands, py, body, grow(halo), grow(rows))
    crop = lambda d, n: {k: lax.slice_in_dim(a, 0, n, axis=row_axis(k, a.ndim)) for k, a in d.items()}
    return crop(outs, h), crop(scat, h + 2 * py)
