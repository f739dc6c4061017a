"""The cross filter and its named configurations (Gaussian, bilateral, joint bilateral, a-trous,
SVGF's spatial filter). Images and guides are (H, W, C) arrays; every parameter is a scalar or an
(H, W) map (a-trous: also (L,) or (L, H, W), one per level). All functions are pure, jittable,
vmappable over a leading batch axis, and differentiable w.r.t. image, guides and parameters.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .core import Plan, Tap, weighted_sum
from .factors import FACTORS, FilterError, LogWeight, objectid_planes

# B3 cubic spline [1, 4, 6, 4, 1] / 16, the a-trous kernel of Dammertz et al. 2010, Sec. 3.
B3 = (1 / 16, 1 / 4, 3 / 8, 1 / 4, 1 / 16)

# Parameter name -> the factor it enables, when ``factors`` is not given.
PARAM_FACTOR = {
    "sigma_s": "spatial", "sigma_color": "color", "color_k": "color_var",
    "sigma_l": "luminance_svgf", "sigma_n": "normal", "sigma_depth": "depth",
    "sigma_z": "depth_svgf", "sigma_albedo": "albedo", "sigma_roughness": "roughness",
}


WINDOWS = ("square", "disc")


def dense_taps(radius: int, dilation: int = 1, window: str = "square") -> tuple[Tap, ...]:
    """The non-centre offsets of a window of radius r, scaled by ``dilation``; no static weight.

    ``window``: 'square', the (2r+1)^2 square; 'disc', the offsets with dy^2 + dx^2 <= r^2, the
    isotropic truncation of the spatial Gaussian (13 taps at r = 2, 317 at r = 10), which is
    the footprint of OpenCV's ``bilateralFilter`` and ``ximgproc.jointBilateralFilter``."""
    if window not in WINDOWS:
        raise FilterError(f"window must be one of {WINDOWS}, got {window!r}")
    r = range(-radius, radius + 1)
    inside = lambda dy, dx: window == "square" or dy * dy + dx * dx <= radius * radius
    return tuple(Tap(dy * dilation, dx * dilation) for dy in r for dx in r
                 if (dy, dx) != (0, 0) and inside(dy, dx))


def line_taps(radius: int, axis: int) -> tuple[Tap, ...]:
    """Non-centre offsets of a 1-D line along ``axis`` (0: vertical, 1: horizontal)."""
    return tuple(Tap(d, 0) if axis == 0 else Tap(0, d) for d in range(-radius, radius + 1) if d)


def b3_taps(level: int) -> tuple[Tap, ...]:
    """Dammertz et al. 2010: the 5x5 B3-spline stencil dilated by 2^level, weights relative to
    the centre (h_i h_j / h_0^2) stored as static log-weights."""
    step = 2 ** level
    h0 = B3[2] * B3[2]
    return tuple(Tap((i - 2) * step, (j - 2) * step, math.log(B3[i] * B3[j] / h0))
                 for i in range(5) for j in range(5) if (i, j) != (2, 2))


# Factors whose p-only features read the pixel's 3x3 neighbourhood (``factors.depth_gradient``,
# ``factors.gauss3x3``), beyond the taps: factor -> radius.
FEATURE_REACH = {"depth": 1, "depth_svgf": 1, "luminance_svgf": 1}


def pass_reach(taps, factors=()) -> int:
    """The reach of one weighted sum over ``taps`` with ``factors``: the farthest distance
    (max(|dy|, |dx|), pixels) of an input pixel that changes an output pixel, its farthest tap
    or the neighbourhood its p-only features read (``FEATURE_REACH``)."""
    return max([max(abs(t.dy), abs(t.dx)) for t in taps]
               + [FEATURE_REACH.get(f, 0) for f in factors] + [0])


def atrous_reach(levels: int, factors=()) -> int:
    """The reach of ``levels`` a-trous passes: level i reads level i - 1's output through its
    B3 taps dilated by 2^i, so the passes' reaches add (2 (2^levels - 1) for the B3 stencil)."""
    return sum(pass_reach(b3_taps(i), factors) for i in range(levels))


def _planes(a, name, hw=None):
    """(H, W, C) -> (C, H, W); half-precision floats are promoted to float32, since the
    weights' exponentials and normalisers need its range (float16 overflows above 65504)."""
    a = jnp.asarray(a)
    if jnp.issubdtype(a.dtype, jnp.floating) and jnp.finfo(a.dtype).bits < 32:
        a = a.astype(jnp.float32)
    if a.ndim != 3:
        raise FilterError(f"{name} must be (H, W, C), got shape {a.shape}")
    if hw is not None and a.shape[:2] != hw:
        raise FilterError(f"{name} is {a.shape[0]}x{a.shape[1]} but the image is {hw[0]}x{hw[1]}")
    return jnp.moveaxis(a, -1, 0)


def _materialise(fn, *args):
    """``fn(*args)``, computed once into buffers. XLA otherwise fuses an a-trous level's weighted
    sum (cheap multiply-adds) into every tap of the next level, recomputing it for each of the
    25 taps (several times the multiply-adds of the whole filter). A conditional's results are
    buffers, so it is a fusion barrier (``lax.optimization_barrier`` is not, on CPU). Its
    predicate is always true but is data, so it is not folded; the other branch never runs."""
    probe = jax.tree.leaves(args)[0].ravel()[0]
    always = jnp.isnan(probe) | ~jnp.isnan(probe)
    zeros = lambda *a: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(fn, *a))
    return jax.lax.cond(always, fn, zeros, *args)


def _to_planes(a):
    """(H, W, C) -> (C, H, W), or None."""
    return None if a is None else jnp.moveaxis(a, -1, 0)


def _param(params, name, hw, dtype):
    if name not in params:
        raise FilterError(f"missing parameter {name!r}; given: {sorted(params)}")
    p = jnp.asarray(params[name], dtype=dtype)
    if p.shape not in ((), hw):
        raise FilterError(f"parameter {name!r} must be a scalar or an {hw[0]}x{hw[1]} map, "
                          f"got shape {p.shape}")
    return p


def infer_factors(params, guides=()) -> tuple[str, ...]:
    """Factors enabled by the given parameter names (and 'objectid' when that guide is given)."""
    names = []
    for k in params:
        if k == "noise_std":
            continue
        if k not in PARAM_FACTOR:
            raise FilterError(f"unknown parameter {k!r}; known: {sorted(PARAM_FACTOR)}")
        f = "color_var_uniform" if k == "color_k" and "noise_std" in params else PARAM_FACTOR[k]
        names.append(f)
    if "objectid" in guides:
        names.append("objectid")
    return tuple(names)


def _guide_planes(guides, hw):
    out = {}
    for k, g in guides.items():
        out[k] = objectid_planes(_planes(g, k, hw)) if k == "objectid" else _planes(g, k, hw)
    return out


def _cross_chw(x, v, guides, params, taps, factors, custom_grad, step=None, pad=None,
               scan=None):
    """cross_filter on planes: x (C, H, W), v (Cv, H, W) or None, guides name -> (C', H, W);
    ``step``/``pad``: traced dilation of the taps and the static padding that covers it.
    Returns (out, vout) channels last: (H, W, C), (H, W, Cv) or None."""
    hw = x.shape[1:]
    coefs, pf, qf = {}, {}, {}
    for name in factors:
        if name not in FACTORS:
            raise FilterError(f"unknown factor {name!r}; known: {sorted(FACTORS)}")
        fac = FACTORS[name]
        missing = [g for g in fac.guides if g not in guides]
        if missing:
            raise FilterError(f"factor {name!r} needs guide(s) {missing}; given: {sorted(guides)}")
        ps = {k: _param(params, k, hw, x.dtype) for k in fac.params}
        coefs[name], p_feat, q_feat = fac.prepare(ps, guides)
        pf.update(p_feat)
        qf.update(q_feat)
    if pad is None:
        pad = (max([abs(t.dy) for t in taps], default=0),
               max([abs(t.dx) for t in taps], default=0))
    plan = Plan(tuple(taps), LogWeight(tuple(factors)), pad, custom_grad, scan)
    return weighted_sum(plan, x, v, coefs, pf, qf, step)


def cross_filter(image, guides=None, params=None, *, taps, factors=None, variance=None,
                 custom_grad=True, scan=None):
    """The one mechanism: out(p) = sum_q w(p,q) x_q / sum_q w(p,q) over ``taps``.

    Args:
      image: (H, W, C) image to filter.
      guides: name -> (H, W, C') guide buffers ('color', 'variance', 'normal', 'depth',
        'albedo', 'objectid', 'roughness'); 'color' defaults to the image itself.
      params: name -> scalar or (H, W) parameter, see ``PARAM_FACTOR``.
      taps: static tuple of ``Tap`` (``dense_taps``, ``b3_taps``, ``line_taps``).
      factors: static tuple of factor names (``factors.FACTORS``); default from ``params``.
      variance: optional (H, W, Cv) variance filtered with squared weights.
      custom_grad: True (default) for the recomputing reverse pass; False for plain autodiff
        (needed for forward-mode ``jax.jvp``).
      scan: True scans over rows of taps: compiles in seconds at any radius. False unrolls
        every tap into static slices (the reverse pass up to 25 taps): faster on small
        stencils, slower to compile on large ones. None (default) unrolls small stencils on
        images of 128x128 and more (``core.scans``).

    Returns:
      (H, W, C) filtered image, or (image, variance) when ``variance`` is given.
    """
    x = _planes(image, "image")
    hw = x.shape[1:]
    guides = dict(guides or {})
    params = dict(params or {})
    factors = infer_factors(params, guides) if factors is None else tuple(factors)
    g = _guide_planes(guides, hw)
    g.setdefault("color", x)
    v = None if variance is None else _planes(variance, "variance", hw)
    if v is not None:
        g.setdefault("variance", v)
    out, vout = _cross_chw(x, v, g, params, taps, factors, custom_grad, scan=scan)
    return out if v is None else (out, vout)


def gaussian(image, sigma_s, *, radius: int = 3, custom_grad=True, scan=None):
    """Gaussian blur as two 1-D normalised passes (exact for a scalar sigma; with an (H, W) map
    each pass uses the sigma of the pixel it writes). (H, W, C) -> (H, W, C)."""
    x = _planes(image, "image")
    p = {"sigma_s": sigma_s}
    x, _ = _cross_chw(x, None, {}, p, line_taps(radius, 1), ("spatial",), custom_grad, scan=scan)
    x, _ = _cross_chw(_to_planes(x), None, {}, p, line_taps(radius, 0), ("spatial",),
                      custom_grad, scan=scan)
    return x


def bilateral(image, sigma_s, sigma_color, *, radius: int = 3, window="square", custom_grad=True,
              scan=None):
    """Bilateral filter (Tomasi & Manduchi 1998): spatial Gaussian x colour Gaussian of the image
    itself over a window of radius r (``dense_taps``: the (2r+1)^2 square, or a disc).
    (H, W, C) -> (H, W, C)."""
    return cross_filter(image, {}, {"sigma_s": sigma_s, "sigma_color": sigma_color},
                        taps=dense_taps(radius, window=window), factors=("spatial", "color"),
                        custom_grad=custom_grad, scan=scan)


def joint_bilateral(image, guides, params, *, radius: int = 3, window="square", factors=None,
                    variance=None, custom_grad=True, scan=None):
    """Joint (cross) bilateral filter: spatial Gaussian (``params['sigma_s']``) x any subset of
    edge-stopping factors over a window of radius r (``dense_taps``: the (2r+1)^2 square, or
    a disc) (Eisemann & Durand 2004, Petschnigg et al. 2004). The factors follow from the
    parameters given unless ``factors`` names them.
    (H, W, C) -> (H, W, C) (or (image, variance) when ``variance`` is given)."""
    return cross_filter(image, guides, params, taps=dense_taps(radius, window=window),
                        factors=factors, variance=variance, custom_grad=custom_grad, scan=scan)


def _per_level(params, levels, hw, dtype):
    """The parameters split into (per level: (L,) or (L, H, W); shared by every level: () or
    (H, W)). Shared ones stay out of the levels' scan: as its inputs they would be repeated,
    and every coefficient made from them saved once per level for the reverse pass."""
    per_level, shared = {}, {}
    for k, v in params.items():
        v = jnp.asarray(v, dtype)
        if v.ndim in (1, 3):
            if v.shape[0] != levels:
                raise FilterError(f"per-level parameter {k!r} has {v.shape[0]} levels, "
                                  f"expected {levels}")
            per_level[k] = v
        elif v.ndim in (0, 2):
            shared[k] = v
        else:
            raise FilterError(f"parameter {k!r} must be (), (L,), (H, W) or (L, H, W), "
                              f"got shape {v.shape}")
        per_pixel = v.shape[1:] if k in per_level else v.shape
        if per_pixel not in ((), hw):
            raise FilterError(f"parameter {k!r} has per-pixel shape {per_pixel}, image is {hw}")
    return per_level, shared


def _atrous_chw(x, v, g, params, levels, factors, custom_grad, scan=True, every_level=True):
    """The a-trous levels on planes; returns [(x, v) after level i for i < levels], each
    channels last ((H, W, C), (H, W, Cv) or None); without ``every_level`` only the last
    (a scan then stacks no per-level outputs: their buffers cost more than a level's packing).

    ``scan``: the levels are one ``lax.scan`` (one compiled body, the B3 taps dilated by a
    traced 2^i, every level padded for the widest); False: a Python loop of static, unrolled
    levels, each padded only for its own reach: less CPU time per call but several times the
    compile time (``python -m studies.bench_filters`` measures both), so the scan stays the
    default."""
    hw = x.shape[1:]
    per_level, shared = _per_level(params, levels, hw, x.dtype)
    reach = 2 * 2 ** (levels - 1)

    def level(x, v, p, i, step):
        gi = dict(g, color=x)
        if v is not None:
            gi["variance"] = v
        if step is None:
            return _cross_chw(x, v, gi, p, b3_taps(i), factors, custom_grad, scan=False)
        return _cross_chw(x, v, gi, p, b3_taps(0), factors, custom_grad, step=step,
                          pad=(reach, reach), scan=None)

    if not scan:
        outs = []
        both = lambda out: (out, tuple(map(_to_planes, out)))
        for i in range(levels):
            p = {**shared, **{k: a[i] for k, a in per_level.items()}}
            out, (x, v) = _materialise(both, level(x, v, p, i, None))
            outs.append(out)
        return outs

    def body(carry, xs):
        out = level(*carry, {**shared, **xs[1]}, None, xs[0])
        return tuple(map(_to_planes, out)), (out if every_level else None)

    steps = jnp.asarray([2 ** i for i in range(levels)], jnp.int32)
    last, stacked = jax.lax.scan(body, (x, v), (steps, per_level))
    if not every_level:
        return [tuple(None if a is None else jnp.moveaxis(a, 0, -1) for a in last)]
    xs, vs = stacked
    return [(xs[i], None if vs is None else vs[i]) for i in range(levels)]


def atrous(image, guides, params, *, levels: int = 5, factors=None, variance=None,
           custom_grad=True, return_levels=False, scan=True):
    """Edge-avoiding a-trous wavelet filter (Dammertz et al. 2010, Sec. 3-4): ``levels``
    passes of the 5x5 B3 stencil dilated by 2^i, each edge-stopped against the current level's
    colour and the given guides. Parameters are scalars, (H, W) maps, or per level (L,) /
    (L, H, W) (Dammertz halve sigma_color each level; see ``atrous_schedule``). Frames carry
    depth, not world position, so the depth-plane factor stands in for the position term.
    (H, W, C) -> (H, W, C) (or (image, variance)). With ``return_levels`` (for SVGF's history
    feedback, ``jaxdenoise.temporal``): the list of every level's output, each as above."""
    x = _planes(image, "image")
    hw = x.shape[1:]
    params = dict(params)
    factors = infer_factors({k: 0 for k in params}, guides) if factors is None else tuple(factors)
    g = _guide_planes(dict(guides or {}), hw)
    v = None if variance is None else _planes(variance, "variance", hw)
    outs = [(jnp.moveaxis(x, 0, -1), None if v is None else jnp.moveaxis(v, 0, -1))]
    outs += _atrous_chw(x, v, g, params, levels, factors, custom_grad, scan,
                        every_level=return_levels)
    outs = [x if v is None else (x, v) for x, v in outs]
    return outs[1:] if return_levels else outs[-1]


def atrous_schedule(sigma, levels: int = 5, ratio: float = 0.5):
    """Per-level sigmas sigma * ratio^i, shape (L,) (Dammertz et al. 2010 halve sigma_rt)."""
    return jnp.asarray(sigma, jnp.float32) * ratio ** jnp.arange(levels, dtype=jnp.float32)


SVGF_DEFAULTS = {"sigma_l": 4.0, "sigma_n": 128.0, "sigma_z": 1.0}
SVGF_FACTORS = ("luminance_svgf", "normal", "depth_svgf")


def svgf_spatial(image, variance, guides, params=None, *, levels: int = 5, custom_grad=True,
                 return_levels=False, scan=True):
    """SVGF's spatial filter (Schied et al. 2017, Sec. 4.4): ``levels`` a-trous passes of the
    5x5 B3 stencil with the weights of eqs. 2-4 (depth, normal, luminance against the 3x3
    Gaussian-prefiltered variance), the variance filtered with squared weights (eq. 5) and fed
    to the next level. Defaults sigma_z 1, sigma_n 128, sigma_l 4, 5 levels.

    Args:
      image: (H, W, 3) (demodulated) colour; variance: (H, W, 1) luminance variance.
      guides: must hold 'normal' (H, W, 3) and 'depth' (H, W, 1); an 'objectid' guide
        (H, W, 1), when given, adds the hard object-id test (an extension: it keeps emitters,
        whose noisy radiance the luminance test lets through next to them, from bleeding
        onto their neighbours; Schied et al. subtract emission before filtering instead).
    Returns:
      (image, variance) after the last level; with ``return_levels`` the list of the
      (image, variance) after every level (SVGF feeds an early level back as its history).
    """
    params = dict(SVGF_DEFAULTS, **(params or {}))
    factors = SVGF_FACTORS + (
        ("objectid",) if "objectid" in (guides or {}) else ())
    return atrous(image, guides, params, levels=levels, factors=factors, variance=variance,
                  custom_grad=custom_grad, return_levels=return_levels, scan=scan)
