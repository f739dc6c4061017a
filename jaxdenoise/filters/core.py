"""The one filtering mechanism: a normalised weighted sum over a static set of taps.

For every pixel p and tap offset o (q = p + o):

    w(p, q) = exp(log s(o) + sum_f L_f(p, q)),      out(p) = sum_q w x_q / sum_q w,

where s(o) is a static spatial weight relative to the centre tap and each enabled edge-stopping
factor f (``factors.py``) adds a log-weight L_f <= 0 that is zero at q = p. The centre tap's
log-weight is set to exactly 0 (weight 1), so the normaliser is >= 1 and any sigma -> 0 gives
the identity instead of 0/0. Taps that fall outside the image get weight 0 (zero-padded "valid"
plane), so borders are renormalised rather than reflected.

Optionally a variance image v is filtered with squared weights (Schied et al. 2017, SVGF, eq. 5
of the variance update): vout(p) = sum_q w^2 v_q / (sum_q w)^2.

Everything here works on planes (C, H, W) and slices of zero-padded planes, the fast layout on
CPU (see issue 3's feasibility notes). Small stencils on large images are unrolled, every tap a
static slice (``scans``). Larger ones are visited row by row: rows that share one pattern of dx
(all rows of a square stencil, the centre included) go through a ``lax.scan`` over dy whose
body unrolls one row with static slices along x; other taps are unrolled. Unrolling every tap
compiles superlinearly in the number of taps; the scan keeps compile time near that of two rows.
Both passes run over bands of a few rows at a time (``bands.py``), so that a band's planes stay
in cache across all its taps. The reverse pass is a ``jax.custom_vjp`` that
recomputes each tap's weight instead of storing it, so gradient memory does not grow with the
number of taps:

    d out / d x_q   = w / W,
    d out / d L     = w (x_q - out) / W,
    d vout / d v_q  = w^2 / W^2,
    d vout / d L    = 2 (w^2 v_q / W^2 - vout w / W),

and the cotangent of L is pulled back to the factor coefficients and guide features with
``jax.vjp`` of the single tap's log-weight. Only the cotangents of inputs that carry a
derivative are computed (the custom VJP's symbolic zeros, ``Perturbed``): guides such as
normal and depth usually carry none.

On CPU the custom VJP runs the fused C++ kernels of ``jaxdenoise.kernels``
(``lax.platform_dependent``) when they cover the plan: a ``LogWeight`` of factors from
``factors.FACTORS``, float32 data, the kernels built and not disabled (``kernel_path``). They
run in its primal (calls that are not differentiated: inference) and in both passes of reverse
mode. The XLA code here is the reference, the path on other platforms and for other plans, of
``custom_grad=False``, and of the primal traced inside ``xla_primal()``: forward mode through
``jaxdenoise.fit.forward``, which inlines that primal and applies ``jax.jvp``, cannot go
through an FFI call.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero

from ..kernels import weighted_sum as kernel
from .bands import banded, slice_add, spatial_axes, take
from .factors import LogWeight, chsum, tap_channels


class Tap(NamedTuple):
    """One tap: integer pixel offset and the log spatial weight relative to the centre.

    ``index``: the tap's channel in per-tap planes (``tap_channels``), set by the tap loop for
    the log-weight callable (None in a plan's taps). Inside the scanned rows ``dy``, ``logw``
    and ``index`` are traced scalars; ``dx`` is always static."""

    dy: int
    dx: int
    logw: float = 0.0
    index: int | None = None


class Plan(NamedTuple):
    """Static configuration of one weighted sum (hashable: it is a custom_vjp static argument).

    Attributes:
      taps: the non-centre taps (the centre, weight 1, is implicit).
      logw: hashable callable ``(tap, coefs, pf, fp, fq) -> log-weight`` ((H, W) or scalar),
        ``coefs`` per-factor coefficients, ``pf`` p-only features (C, H, W), ``fp`` and ``fq``
        the shared features at p and at q = p + (dy, dx).
      pad: (py, px) zero padding, at least the largest |dy|, |dx|.
      custom_grad: use the recomputing custom VJP (reverse mode only); False uses plain
        autodiff through the loop (supports forward mode, stores every tap's residuals).
      scan: visit rows of taps with ``lax.scan`` (compile time of one row); False unrolls
        every tap with static slices (compile time grows with the number of taps); None (the
        default) unrolls small stencils on large images (``scans``).
        Under plain ``jax.jit`` (XLA:CPU's default fusion emitters) the scanned loop runs
        5-11x slower; use ``jaxdenoise.xla.jit``. The custom reverse pass unrolls only
        up to ``UNROLL_MAX_TAPS['reverse']`` taps (its unrolled code compiles slowly).
      band_rows: rows per band; None picks them from the padding (``bands.band_layout``).
      image_features: names of shared features that are the image itself (set by
        ``weighted_sum``, which leaves them out of ``qf``: the kernels read and differentiate
        them as x, and the XLA path puts x back in).
    """

    taps: tuple[Tap, ...]
    logw: Callable
    pad: tuple[int, int]
    custom_grad: bool = True
    scan: bool | None = None
    band_rows: int | None = None
    image_features: frozenset = frozenset()


_CENTRE = Tap(0, 0)


# Unrolled static slices beat the row scan on small stencils and cost compile time on large
# ones (joint bilateral with colour, normal and depth, 512x512, 64-row bands, one process,
# interleaved). Forward: radius 2 (25 taps) 22.3 against 36.5 ms, compile 1.0 against 0.5 s;
# radius 3 (49 taps) 59 against 83 ms, 1.5 against 0.7 s; radius 5 (121 taps) 81 against
# 84 ms, 4.6 against 0.8 s. Reverse (gradient w.r.t. parameters and image, forward included):
# radius 2 114 against 122 ms (best of 7), compile 4.4 against 2.4 s; the 5-level a-trous
# 589 against 765 ms, compile 7.8 against 5.1 s. Compile time does not depend on the image
# size and run time does, so small images (below UNROLL_MIN_PIXELS) always scan.
UNROLL_MAX_TAPS = {"forward": 49, "reverse": 25}
UNROLL_MIN_PIXELS = 128 * 128


def scans(plan, pixels, reverse=False) -> bool:
    """Whether a pass over an image of ``pixels`` pixels visits rows of taps in a scan
    (``Plan.scan``: None picks; False unrolls, the custom reverse pass only up to
    ``UNROLL_MAX_TAPS['reverse']`` taps)."""
    taps = len(set(plan.taps) | {_CENTRE})
    if plan.scan is None:
        return pixels < UNROLL_MIN_PIXELS or taps > UNROLL_MAX_TAPS[
            "reverse" if reverse else "forward"]
    return plan.scan or (reverse and taps > UNROLL_MAX_TAPS["reverse"])


def _window(a, tap: Tap, pad, hw):
    """The (.., H, W) window of a padded plane stack at a static offset: x_{p+o} for all p."""
    (py, px), (h, w) = pad, hw
    return a[..., py + tap.dy:py + tap.dy + h, px + tap.dx:px + tap.dx + w]


def _pad(a, pad):
    py, px = pad
    return jnp.pad(a, [(0, 0)] * (a.ndim - 2) + [(py, py), (px, px)])


def _split_rows(taps):
    """(unrolled taps, scanned groups): each group (dys, dxs, (rows, len(dxs)) log-weights,
    (rows,) channels of each row's first tap) holds the rows (two or more) that share one
    pattern of dx.

    The centre tap is added to its row (its log-weight is forced to 0 in ``_tap_logw``), so
    that a square stencil is rows of one pattern (one group); a disc has a few patterns, one
    scan each. Rows whose pattern no other row shares are unrolled."""
    taps = tuple(sorted(set(taps) | {_CENTRE}, key=lambda t: (t.dy, t.dx)))
    rows = {}
    for t in taps:
        rows.setdefault(t.dy, []).append(t)
    patterns = {}
    for dy, row in rows.items():
        patterns.setdefault(tuple(t.dx for t in row), []).append(dy)
    channel = tap_channels(taps)
    groups = tuple((tuple(dys), dxs, np.array([[t.logw for t in rows[dy]] for dy in dys]),
                    np.array([channel[(dy, dxs[0])] for dy in dys]))
                   for dxs, dys in patterns.items() if len(dys) >= 2)
    scanned = {dy for dys, _, _, _ in groups for dy in dys}
    return tuple(t for t in taps if t.dy not in scanned), groups


def _tap_logw(plan, tap, centre, coefs, pf, fp, fq):
    """The tap's log-weight, exactly 0 at the centre (``centre``: a bool, or traced)."""
    if centre is True:
        return 0.0
    logw = plan.logw(tap, coefs, pf, fp, fq)
    return logw if centre is False else jnp.where(centre, 0.0, logw)


def _tap_loop(plan, hw, padded, fn, carry, scat, scan, step=None):
    """Visit every tap and the centre: ``carry, contrib = fn(carry, tap, windows, centre)``.

    ``windows`` maps each name of ``padded`` to its window at the tap; ``contrib`` maps names
    of ``scat`` (padded accumulators) to (.., H, W) values added at the tap's window (the
    transpose of taking the window). ``step`` (a traced int, or None for 1) dilates every
    offset, so that all a-trous levels share one compiled loop; ``scan``: rows of taps in a
    ``lax.scan``, or every tap unrolled (``scans``). Returns (carry, scat)."""
    (py, px), (h, w) = plan.pad, hw
    scale = (lambda d: d) if step is None else (lambda d: d * step)

    def one_row(carry, scat, dy, row):
        oy = py + scale(dy)
        rows = {n: take(a, oy, h, spatial_axes(n, a)[0]) for n, a in padded.items()}
        row_acc = {n: jnp.zeros(a.shape[:-2] + (h, a.shape[-1]), a.dtype) for n, a in scat.items()}
        for dx, lw, centre, index in row:
            ox = px + scale(dx)
            win = {n: take(r, ox, w, spatial_axes(n, r)[1]) for n, r in rows.items()}
            carry, contrib = fn(carry, Tap(scale(dy), scale(dx), lw, index), win, centre)
            for n, c in contrib.items():
                row_acc[n] = slice_add(row_acc[n], ox, c, c.ndim - 1)
        for n, r in row_acc.items():
            scat[n] = slice_add(scat[n], oy, r, r.ndim - 2)
        return carry, scat

    channel = tap_channels(plan.taps)
    unrolled, groups = _split_rows(plan.taps) if scan else (
        tuple(sorted(set(plan.taps) | {_CENTRE})), ())
    for dy in sorted({t.dy for t in unrolled}):
        row = [(t.dx, t.logw, t.dy == 0 and t.dx == 0, channel[(t.dy, t.dx)])
               for t in unrolled if t.dy == dy]
        carry, scat = one_row(carry, scat, dy, row)

    for dys, dxs, logw, first in groups:
        def body(state, xs, dxs=dxs):
            dy, lw, ch = xs
            row = [(dx, lw[j], (dy == 0) if dx == 0 else False, ch + j)
                   for j, dx in enumerate(dxs)]
            return one_row(*state, dy, row), None

        xs = (jnp.asarray(dys, jnp.int32), jnp.asarray(logw, jnp.result_type(float)),
              jnp.asarray(first, jnp.int32))
        (carry, scat), _ = lax.scan(body, (carry, dict(scat)), xs)
    return carry, scat


def _flat(prefix, tree):
    """(name -> leaf, and the inverse: such a dict -> the tree): a pytree as named arrays, so
    that ``bands`` can slice its leaves by name."""
    leaves, treedef = jax.tree.flatten(tree)
    names = [f"{prefix}{i}" for i in range(len(leaves))]
    return dict(zip(names, leaves)), lambda d: jax.tree.unflatten(treedef, [d[n] for n in names])


def _with_image(plan, x, qf):
    """``qf`` with the features that are the image put back (``Plan.image_features``)."""
    return {**qf, **{n: x for n in plan.image_features}}


def _forward(plan, x, v, coefs, pf, qf, step):
    """Weighted sums of x (and w^2-weighted of v) on the XLA path. Returns ((out, vout), W),
    out (H, W, C); ``qf`` unpadded (C', H, W), without the ``Plan.image_features``.

    Weights are computed on planes, but the sums accumulate in (H, W, C): XLA then reads each
    tap's weight plane once for all channels, and the result needs no transpose (a transpose
    fused into the final sum made it 2x slower on CPU). The image is processed in bands
    (``bands.py``)."""
    c, h, w = x.shape
    (py, px) = plan.pad
    qf = {n: _pad(a, plan.pad) for n, a in _with_image(plan, x, qf).items()}
    # Transposed, then padded channels last: padding planes first made XLA add a copy.
    hwc = lambda a: jnp.pad(jnp.moveaxis(a, 0, -1), ((py, py), (px, px), (0, 0)))
    halo = {"_hwc_x": hwc(jnp.concatenate([x, jnp.ones((1, h, w), x.dtype)])), **qf}  # + W
    if v is not None:
        halo["_hwc_v"] = hwc(v)
    cflat, cback = _flat("c", jax.tree.map(jnp.asarray, coefs))
    rows = {**cflat, **{"p_" + n: a for n, a in pf.items()}}

    def band(hb, rb):
        hw = (hb["_hwc_x"].shape[0] - 2 * plan.pad[0], w)
        cb, pfb = cback(rb), {n: rb["p_" + n] for n in pf}
        fp = {n: _window(hb[n], _CENTRE, plan.pad, hw) for n in qf}

        def tap_fn(carry, tap, win, centre):
            acc, vacc = carry
            wt = jnp.exp(_tap_logw(plan, tap, centre, cb, pfb, fp, win))
            if v is not None:
                # Two sums read the weight: without the barrier XLA recomputed every tap's
                # exp inside the variance sum (SVGF's spatial filter, 512x512, in one process:
                # 69.5 against 93.3 ms and 130 against 154 ms; its gradient 662 against 713).
                wt = lax.optimization_barrier(wt)
            acc = acc + wt[..., None] * win["_hwc_x"]
            if v is not None:
                vacc = vacc + (wt * wt)[..., None] * win["_hwc_v"]
            return (acc, vacc), {}

        init = (jnp.zeros(hw + (c + 1,), x.dtype),
                None if v is None else jnp.zeros(hw + (v.shape[0],), v.dtype))
        (acc, vacc), _ = _tap_loop(plan, hw, hb, tap_fn, init, {}, scans(plan, h * w), step)
        outs = {"_hwc_acc": acc}
        if v is not None:
            outs["_hwc_vacc"] = vacc
        return outs, {}

    outs, _ = banded(h, plan.pad[0], plan.band_rows, halo, rows, band)
    acc = outs["_hwc_acc"]
    wsum = acc[..., c]
    out = acc[..., :c] / wsum[..., None]
    vout = outs["_hwc_vacc"] / (wsum * wsum)[..., None] if v is not None else None
    return (out, vout), wsum


def _kernel_factors(plan, x, v, coefs, pf, qf):
    """The plan's factor names when the CPU kernels cover this call, else None."""
    if not isinstance(plan.logw, LogWeight):
        return None
    ok = kernel.supported(plan.logw.factors, plan.taps, x, v, coefs, pf, qf)
    return plan.logw.factors if ok else None


def _dispatch(plan, kernel_fn, xla_fn, *args):
    """``kernel_fn(factors, taps, *args)`` on CPU when the kernels cover the plan, else (and on
    every other platform) ``xla_fn(*args)``."""
    factors = _kernel_factors(plan, *args[:5])
    if factors is None:
        return xla_fn(*args)
    kernel_fn = partial(kernel_fn, image_features=plan.image_features)
    return lax.platform_dependent(*args, cpu=partial(kernel_fn, factors, plan.taps),
                                  default=xla_fn)


def _forward_any(plan, x, v, coefs, pf, qf, step):
    return _dispatch(plan, kernel.forward, partial(_forward, plan), x, v, coefs, pf, qf, step)


_XLA_PRIMAL = contextvars.ContextVar("jaxdenoise_xla_primal", default=False)


@contextlib.contextmanager
def xla_primal():
    """Within this context, weighted sums traced keep their custom VJP's primal on the XLA
    path, so that the primal, once inlined (``jaxdenoise.fit.forward.without_custom_vjp``),
    admits forward-mode derivatives; outside it the primal runs the kernels where they cover
    the plan. Read at trace time: a function jitted before keeps the path it was traced with."""
    token = _XLA_PRIMAL.set(True)
    try:
        yield
    finally:
        _XLA_PRIMAL.reset(token)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _weighted_sum_vjp(plan, x, v, coefs, pf, qf, step):
    if _XLA_PRIMAL.get():
        return _forward(plan, x, v, coefs, pf, qf, step)[0]
    return _forward_any(plan, x, v, coefs, pf, qf, step)[0]


@jax.tree_util.register_static
@dataclasses.dataclass(frozen=True)
class Perturbed:
    """Which inputs of one weighted sum carry a derivative (static, a residual of the custom
    VJP): the reverse pass computes only their cotangents. Guides such as normal and depth
    are rarely differentiated, and their cotangents are a large share of the kernels'
    reverse stores.

    Attributes: x, v: whether the image and the variance do; pf, qf: the names of the
    features that do."""

    x: bool
    v: bool
    pf: frozenset
    qf: frozenset


def _fwd(plan, x, v, coefs, pf, qf, step):
    # symbolic_zeros: every array leaf comes as a CustomVJPPrimal (value, perturbed).
    value = lambda t: jax.tree.map(lambda a: a.value, t)
    moved = lambda d: frozenset(n for n, a in d.items() if a.perturbed)
    needs = Perturbed(x.perturbed, v is not None and v.perturbed, moved(pf), moved(qf))
    x, v, coefs, pf, qf, step = value((x, v, coefs, pf, qf, step))
    (out, vout), wsum = _forward_any(plan, x, v, coefs, pf, qf, step)
    return (out, vout), (x, v, coefs, pf, qf, step, out, vout, wsum, needs)


def _reduce_to(ct, like):
    """Sum an (H, W) cotangent back to the shape of the coefficient (scalar or (H, W))."""
    return ct if ct.shape == jnp.shape(like) else ct.sum()


def _dense(ct, primal):
    """An output cotangent as an array (symbolic zeros come for outputs the loss ignores)."""
    if primal is None:
        return None
    return jnp.zeros_like(primal) if isinstance(ct, SymbolicZero) else ct


def _bwd(plan, res, cts):
    x, v, coefs, pf, qf, step, out, vout, wsum, needs = res
    g, gv = _dense(cts[0], out), _dense(cts[1], vout)
    gx, gvv, g_coefs, g_pf, g_qf = _dispatch(
        plan, partial(kernel.backward, needs=needs), partial(_bwd_xla, plan), x, v, coefs, pf,
        qf, step, out, vout, wsum, g, gv)
    # None: a zero cotangent, which lets XLA drop the unperturbed inputs' share of the XLA
    # path's reverse pass (the kernels skip it through ``needs``).
    keep = lambda d, names: {n: (a if n in names else None) for n, a in d.items()}
    return (gx if needs.x else None, gvv if needs.v else None, g_coefs,
            keep(g_pf, needs.pf), keep(g_qf, needs.qf), None)


def _bwd_xla(plan, x, v, coefs, pf, qf, step, out, vout, wsum, g, gv):
    """The reverse pass on the XLA path: cotangents of (x, v, coefs, pf, qf), qf unpadded,
    the ``Plan.image_features``' added to x's."""
    qf = {n: _pad(a, plan.pad) for n, a in _with_image(plan, x, qf).items()}
    # The outputs and their cotangents are (H, W, C); the reverse pass works on planes.
    planes = lambda a: None if a is None else jnp.moveaxis(a, -1, 0)
    g, gv, out, vout = planes(g), planes(gv), planes(out), planes(vout)
    c, h, w = x.shape
    # Coefficients broadcast to planes so that per-tap cotangents are planes, reduced once.
    cflat, cback = _flat("c", jax.tree.map(lambda a: jnp.broadcast_to(a, (h, w)), coefs))
    rows = {**cflat, **{"p_" + n: a for n, a in pf.items()},
            "g": g, "inv_w": 1.0 / wsum, "g_out": chsum(g * out)}
    halo = {"_x": _pad(x, plan.pad), "_m": _pad(jnp.ones((1, h, w), x.dtype), plan.pad), **qf}
    if v is not None:
        rows.update(gv=gv, gv_vout=chsum(gv * vout))
        halo["_v"] = _pad(v, plan.pad)

    def band(hb, rb):
        hw = (hb["_x"].shape[-2] - 2 * plan.pad[0], w)
        cb, pfb, gb, inv_w = cback(rb), {n: rb["p_" + n] for n in pf}, rb["g"], rb["inv_w"]
        fp = {n: _window(hb[n], _CENTRE, plan.pad, hw) for n in qf}

        def tap_fn(carry, tap, win, centre):
            fq = {n: win[n] for n in qf}
            logw, pull = jax.vjp(
                lambda cb, p, a, b: jnp.broadcast_to(_tap_logw(plan, tap, centre, cb, p, a, b),
                                                     hw),
                cb, pfb, fp, fq)
            a = jnp.exp(logw) * win["_m"][0] * inv_w
            g_logw = a * (chsum(gb * win["_x"]) - rb["g_out"])
            contrib = {"_x": gb * a}
            if v is not None:
                a2 = a * a
                contrib["_v"] = rb["gv"] * a2
                g_logw = g_logw + 2.0 * (a2 * chsum(rb["gv"] * win["_v"]) - rb["gv_vout"] * a)
            dc, dp, dfp, dfq = pull(g_logw)
            contrib.update({"q_" + n: d for n, d in dfq.items()})
            carry = jax.tree.map(jnp.add, carry, (dc, dp, dfp))
            return carry, contrib

        scat = {"_x": jnp.zeros_like(hb["_x"]),
                **{"q_" + n: jnp.zeros_like(hb[n]) for n in qf}}
        if v is not None:
            scat["_v"] = jnp.zeros_like(hb["_v"])
        zeros = jax.tree.map(jnp.zeros_like, (cb, pfb, fp))
        (g_c, g_pf, g_fp), scat = _tap_loop(plan, hw, hb, tap_fn, zeros, scat,
                                            scans(plan, h * w, reverse=True), step)
        outs = {**{"g" + n: a for n, a in _flat("c", g_c)[0].items()},
                **{"gp_" + n: a for n, a in g_pf.items()},
                **{"gf_" + n: a for n, a in g_fp.items()}}
        return outs, scat

    outs, scat = banded(h, plan.pad[0], plan.band_rows, halo, rows, band, reverse=True)
    centre = lambda a: _window(a, _CENTRE, plan.pad, (h, w))
    gx = centre(scat["_x"])
    gvv = centre(scat["_v"]) if v is not None else None
    py, px = plan.pad
    sl = (Ellipsis, slice(py, py + h), slice(px, px + w))
    g_qf = {n: scat["q_" + n][sl] + outs["gf_" + n] for n in qf}
    g_pf = {n: outs["gp_" + n] for n in pf}
    g_coefs = jax.tree.map(_reduce_to, cback({n: outs["g" + n] for n in cflat}), coefs)
    for n in plan.image_features:
        gx = gx + g_qf.pop(n)
    return gx, gvv, g_coefs, g_pf, g_qf


_weighted_sum_vjp.defvjp(_fwd, _bwd, symbolic_zeros=True)


def weighted_sum(plan: Plan, x, v, coefs, pf, qf, step=None):
    """Run one weighted sum.

    Args:
      plan: static ``Plan``.
      x: (C, H, W) image planes.
      v: (Cv, H, W) variance planes filtered with squared weights, or None.
      coefs: pytree of per-factor coefficients, each scalar or (H, W).
      pf: dict of p-only feature planes (C', H, W) (read at the centre pixel only).
      qf: dict of shared feature planes (C', H, W), read at p and at q (zero-padded here).
      step: None, or a (traced) int32 dilation of every offset; ``plan.pad`` must cover the
        largest dilated offset.

    Returns:
      (out, vout): (H, W, C) and (H, W, Cv) or None (channels last, unlike the inputs).
    """
    if isinstance(plan.logw, LogWeight):
        plan.logw.check(plan.taps, pf, qf)
    if plan.custom_grad:
        # A feature that is the image (the same array) goes in once: the custom VJP's rules
        # see each argument as a separate input and could not tell.
        same = frozenset(n for n, a in qf.items() if a is x)
        plan = plan._replace(image_features=plan.image_features | same)
        qf = {n: a for n, a in qf.items() if n not in same}
        return _weighted_sum_vjp(plan, x, v, coefs, pf, qf, step)
    return _forward(plan, x, v, coefs, pf, qf, step)[0]
