"""The weighted sum's kernels as JAX functions: packing a plan's factors, coefficients and
features into the planes and layout that ``weighted_sum.cc`` reads, the two FFI calls, and the
unpacking of the reverse pass's planes into the cotangents of ``core.weighted_sum``'s
arguments.

A factor whose coefficients are all scalars passes them as scalars (the kernels hold them in a
row and sum their cotangents); the others' coefficients become (H, W) planes (the reverse pass
returns per-pixel cotangents, summed here for a scalar among planes). Features are stacked by
name. The layout is an int32 array: [C, Cv, K, P, Q, H, W, number of factors, Ks] and per
factor [code, first coefficient (plane or scalar), first q-feature channel, q-feature
channels, second q-feature's channel, first p-feature channel, whether the first q-feature is
the image itself, whether its coefficients are scalars]. The features that are the image
(``image_features``: the colour guide of the joint bilateral and a-trous, left out of ``qf``
by ``core.weighted_sum``) are not stacked: their factors read x's planes, and the reverse
pass adds their cotangents into x's. Batches (``vmap``) reach the kernels as leading
dimensions of every buffer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import TARGETS, enabled

# factor name -> (kernel code, q-features read (the first's channels are the distance's), the
# p-only feature read or None); codes as in weighted_sum.cc's enum Code. The tap logits' p-only
# feature has one channel per tap, numbered as ``filters.factors.tap_channels`` does.
FACTOR_LAYOUT = {
    "spatial": (0, (), None),
    "color": (1, ("color",), None),
    "albedo": (1, ("albedo",), None),
    "roughness": (1, ("roughness",), None),
    "color_var_uniform": (2, ("color",), None),
    "color_var": (3, ("color", "variance"), None),
    "luminance_svgf": (4, ("luminance",), None),
    "normal": (5, ("normal",), None),
    "depth": (6, ("depth",), "depth_grad"),
    "depth_svgf": (7, ("depth",), "depth_grad"),
    "objectid": (8, ("objectid",), None),
    "tap_logits": (9, (), "tap_logits"),
}
F32 = jnp.float32


def layout_of(name):
    """FACTOR_LAYOUT of a log-weight term: "name@feature" (``filters.factors.factor_of``)
    reads ``feature`` in place of its factor's first q-feature."""
    base, _, feature = name.partition("@")
    code, qn, pn = FACTOR_LAYOUT[base]
    return code, ((feature,) + qn[1:] if feature else qn), pn


def supported(factors, taps, x, v, coefs, pf, qf) -> bool:
    """Whether the kernels cover this weighted sum: enabled, factors known, float32 data, every
    coefficient a scalar or an (H, W) plane, at least one tap."""
    if not (enabled() and taps and all(f.partition("@")[0] in FACTOR_LAYOUT for f in factors)):
        return False
    hw = x.shape[1:]
    arrays = [x] + ([] if v is None else [v]) + list(pf.values()) + list(qf.values())
    leaves = jax.tree.leaves(coefs)
    return (all(a.dtype == F32 for a in arrays)
            and all(jnp.result_type(c) == F32 and jnp.shape(c) in ((), hw) for c in leaves)
            and all(a.shape[1:] == hw for a in arrays))


def _offsets(feats):
    names = sorted(feats)
    starts = np.cumsum([0] + [feats[n].shape[0] for n in names])
    return names, dict(zip(names, starts[:-1].tolist()))


def _stack(planes, hw):
    return jnp.concatenate(planes) if planes else jnp.zeros((0,) + hw, F32)


def _scalar(coefs) -> bool:
    """Whether a factor's coefficients all are scalars (passed as such, not as planes)."""
    return all(jnp.shape(a) == () for a in coefs)


def pack(factors, taps, x, v, coefs, pf, qf, image_features=frozenset()):
    """(planes: x, v, coef, scal, pf, qf; static attributes: layout, taps, tap_logw)."""
    c, h, w = x.shape
    hw = (h, w)
    qnames, qoff = _offsets(qf)
    pnames, poff = _offsets(pf)
    coef_planes, scalars, rows = [], [], []
    for name in factors:
        code, qn, pn = layout_of(name)
        scalar = _scalar(coefs[name])
        if scalar:
            k0 = len(scalars)
            scalars += [jnp.asarray(a, F32) for a in coefs[name]]
        else:
            k0 = len(coef_planes)
            coef_planes += [jnp.broadcast_to(jnp.asarray(a, F32), hw)[None]
                            for a in coefs[name]]
        from_x = bool(qn) and qn[0] in image_features
        rows += [code, k0, 0 if from_x or not qn else qoff[qn[0]],
                 (c if from_x else qf[qn[0]].shape[0]) if qn else 0,
                 qoff[qn[1]] if len(qn) > 1 else 0, poff[pn] if pn else 0, int(from_x),
                 int(scalar)]
    v = jnp.zeros((0,) + hw, F32) if v is None else v
    scal = jnp.stack(scalars) if scalars else jnp.zeros((0,), F32)
    planes = (x, v, _stack(coef_planes, hw), scal, _stack([pf[n] for n in pnames], hw),
              _stack([qf[n] for n in qnames], hw))
    layout = [c, v.shape[0], len(coef_planes), planes[4].shape[0], planes[5].shape[0], h, w,
              len(factors), len(scalars)] + rows
    attrs = dict(layout=np.asarray(layout, np.int32),
                 taps=np.asarray([(t.dy, t.dx) for t in taps], np.int32).ravel(),
                 tap_logw=np.asarray([t.logw for t in taps], np.float32))
    return planes, attrs


def _step(step):
    return jnp.asarray(1 if step is None else step, jnp.int32)


def forward(factors, taps, x, v, coefs, pf, qf, step, image_features=frozenset()):
    """The kernel's forward pass: ((out (H, W, C), vout (H, W, Cv) or None), W (H, W))."""
    planes, attrs = pack(factors, taps, x, v, coefs, pf, qf, image_features)
    c, h, w = x.shape
    cv = planes[1].shape[0]
    shapes = [jax.ShapeDtypeStruct(s, F32) for s in ((h, w, c), (h, w, cv), (h, w))]
    call = jax.ffi.ffi_call(TARGETS["fwd"], shapes, vmap_method="broadcast_all")
    out, vout, wsum = call(*planes, _step(step), **attrs)
    return (out, None if v is None else vout), wsum


def grads_wanted(factors, needs, image_features=frozenset()):
    """The reverse kernel's ``grads`` attribute: [x, v, then per factor whether its features
    need cotangents], from ``needs`` (``filters.core.Perturbed``; None: everything)."""
    if needs is None:
        return np.ones(2 + len(factors), np.int32)
    moved = needs.qf | needs.pf | (image_features if needs.x else frozenset())
    feats = lambda name: [n for n in layout_of(name)[1] + (layout_of(name)[2],) if n]
    per_factor = [any(n in moved for n in feats(f)) for f in factors]
    return np.asarray([needs.x, needs.v] + per_factor, np.int32)


def backward(factors, taps, x, v, coefs, pf, qf, step, out, vout, wsum, g, gv, needs=None,
             image_features=frozenset()):
    """The kernel's reverse pass: cotangents (x, v, coefs, pf, qf) like the arguments, x's
    including those of the ``image_features``; only those of the inputs in ``needs``
    (``filters.core.Perturbed``, None: all) are computed, and the others are left unwritten
    (any values): the caller must drop them, as ``core._bwd`` does."""
    planes, attrs = pack(factors, taps, x, v, coefs, pf, qf, image_features)
    attrs["grads"] = grads_wanted(factors, needs, image_features)
    c, h, w = x.shape
    if v is None:
        vout = gv = jnp.zeros((h, w, 0), F32)
    shapes = [jax.ShapeDtypeStruct(p.shape, F32) for p in planes]
    call = jax.ffi.ffi_call(TARGETS["bwd"], shapes, vmap_method="broadcast_all")
    gx, gvar, gcoef, gscal, gpf, gqf = call(*planes, _step(step), out, vout, wsum, g, gv,
                                            **attrs)
    g_coefs, k, j = {}, 0, 0
    for name in factors:
        vals, scalar = [], _scalar(coefs[name])
        for a in coefs[name]:
            if scalar:
                vals.append(gscal[j])
                j += 1
            else:
                vals.append(gcoef[k] if jnp.shape(a) == (h, w) else gcoef[k].sum())
                k += 1
        g_coefs[name] = type(coefs[name])(vals)
    split = lambda feats, planes: {n: planes[o:o + feats[n].shape[0]]
                                   for n, o in _offsets(feats)[1].items()}
    return gx, None if v is None else gvar, g_coefs, split(pf, gpf), split(qf, gqf)
