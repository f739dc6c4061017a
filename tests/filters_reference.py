"""Plain NumPy float64 reference of the cross filters, written from the papers' formulas, pixel
offsets gathered with index arrays (no padding tricks, no log-domain weights), to test
``jaxdenoise.filters`` against. Images HWC."""

from __future__ import annotations

import numpy as np

LUMA = np.array([0.2126, 0.7152, 0.0722])
B3 = np.array([1, 4, 6, 4, 1]) / 16.0


def gauss3x3(v):
    """[1,2,1]^2/16 blur with edge clamping, (H, W, C)."""
    h, w = v.shape[:2]
    p = np.pad(v, ((1, 1), (1, 1), (0, 0)), mode="edge")
    k = np.array([0.25, 0.5, 0.25])
    out = np.zeros_like(v, dtype=np.float64)
    for i in range(3):
        for j in range(3):
            out += k[i] * k[j] * p[i:i + h, j:j + w]
    return out


def depth_gradient(z):
    """(H, W, 1) -> dz/dy, dz/dx (H, W): the smaller-magnitude one-sided difference."""
    z = z[..., 0].astype(np.float64)
    out = []
    for axis in (0, 1):
        n = z.shape[axis]
        if n == 1:
            out.append(np.zeros_like(z))
            continue
        fwd = np.zeros_like(z)
        bwd = np.zeros_like(z)
        for i in range(n):
            take = lambda k: np.take(z, k, axis=axis)
            f = take(i + 1) - take(i) if i + 1 < n else take(i) - take(i - 1)
            b = take(i) - take(i - 1) if i > 0 else take(i + 1) - take(i)
            idx = [slice(None)] * 2
            idx[axis] = i
            fwd[tuple(idx)], bwd[tuple(idx)] = f, b
        out.append(np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd))
    return out


def factor_weight(name, P, G, gq, dy, dx):
    """Weight of factor ``name`` for offset (dy, dx): P params (scalar or (H, W)), G guides at
    p (HWC, float64), gq guides gathered at q."""
    if name == "spatial":
        return np.exp(-(dy * dy + dx * dx) / (2 * P["sigma_s"] ** 2))
    if name == "color":
        d2 = ((G["color"] - gq["color"]) ** 2).sum(-1)
        return np.exp(-d2 / (2 * P["sigma_color"] ** 2))
    if name == "color_var_uniform":
        d2 = ((G["color"] - gq["color"]) ** 2).mean(-1)
        s2 = P["noise_std"] ** 2
        return np.exp(-np.maximum(0, d2 - 2 * s2) / (1e-10 + P["color_k"] ** 2 * 2 * s2))
    if name == "color_var":
        d2 = ((G["color"] - gq["color"]) ** 2).mean(-1)
        vp, vq = G["variance"][..., 0], gq["variance"][..., 0]
        num = np.maximum(0, d2 - (vp + np.minimum(vp, vq)))
        return np.exp(-num / (1e-10 + P["color_k"] ** 2 * (vp + vq)))
    if name == "luminance_svgf":
        lp, lq = G["color"] @ LUMA, gq["color"] @ LUMA
        sd = np.sqrt(gauss3x3(G["variance"])[..., 0] + 1e-10)
        return np.exp(-np.abs(lp - lq) / (P["sigma_l"] * sd + 1e-10))
    if name == "normal":
        dot = (G["normal"] * gq["normal"]).sum(-1)
        return np.maximum(0.0, np.minimum(dot, 1.0)) ** P["sigma_n"]
    if name == "depth":
        gy, gx = depth_gradient(G["depth"])
        zp, zq = G["depth"][..., 0], gq["depth"][..., 0]
        d = (zq - (zp + dy * gy + dx * gx)) / np.maximum(np.abs(zp), 1e-6)
        return np.exp(-d * d / (2 * P["sigma_depth"] ** 2))
    if name == "depth_svgf":
        gy, gx = depth_gradient(G["depth"])
        zp, zq = G["depth"][..., 0], gq["depth"][..., 0]
        return np.exp(-np.abs(zp - zq) / (P["sigma_z"] * np.abs(gy * dy + gx * dx) + 1e-6))
    if name == "albedo":
        d2 = ((G["albedo"] - gq["albedo"]) ** 2).sum(-1)
        return np.exp(-d2 / (2 * P["sigma_albedo"] ** 2))
    if name == "roughness":
        d2 = ((G["roughness"] - gq["roughness"]) ** 2).sum(-1)
        return np.exp(-d2 / (2 * P["sigma_roughness"] ** 2))
    if name == "objectid":
        return (G["objectid"][..., 0] == gq["objectid"][..., 0]).astype(np.float64)
    raise KeyError(name)


def cross_filter(x, guides, params, offsets, factors, spatial=None, variance=None):
    """Normalised weighted sum over ``offsets`` (list of (dy, dx), centre included or not).

    spatial: optional dict (dy, dx) -> static weight relative to the centre. Taps outside the
    image are skipped. Returns out (and the w^2-filtered variance when ``variance`` is given)."""
    x = np.asarray(x, np.float64)
    h, w, _ = x.shape
    G = {k: np.asarray(v, np.float64) for k, v in guides.items()}
    G.setdefault("color", x)
    if variance is not None:
        G.setdefault("variance", np.asarray(variance, np.float64))
    P = {k: np.asarray(v, np.float64) for k, v in params.items()}
    yy, xx = np.mgrid[0:h, 0:w]
    num = np.zeros_like(x)
    den = np.zeros((h, w))
    vnum = None if variance is None else np.zeros((h, w) + variance.shape[2:])
    offsets = set(offsets) | {(0, 0)}
    for dy, dx in sorted(offsets):
        qy, qx = yy + dy, xx + dx
        valid = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
        qy, qx = np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)
        gq = {k: g[qy, qx] for k, g in G.items()}
        wt = np.ones((h, w)) * (1.0 if spatial is None else spatial[(dy, dx)])
        if (dy, dx) != (0, 0):
            for f in factors:
                wt = wt * factor_weight(f, P, G, gq, dy, dx)
        wt = wt * valid
        num += wt[..., None] * x[qy, qx]
        den += wt
        if variance is not None:
            vnum += (wt * wt)[..., None] * np.asarray(variance, np.float64)[qy, qx]
    out = num / den[..., None]
    return out if variance is None else (out, vnum / (den * den)[..., None])


def dense(radius, step=1):
    r = range(-radius, radius + 1)
    return [(dy * step, dx * step) for dy in r for dx in r]


def b3_spatial(step):
    return {((i - 2) * step, (j - 2) * step): B3[i] * B3[j] / B3[2] ** 2
            for i in range(5) for j in range(5)}


def atrous(x, guides, params, factors, levels, variance=None):
    """Dammertz et al. 2010 a-trous: per-level params (L,) arrays or scalars."""
    x = np.asarray(x, np.float64)
    v = variance
    for i in range(levels):
        step = 2 ** i
        p = {k: (np.asarray(a)[i] if np.ndim(a) in (1, 3) else a) for k, a in params.items()}
        g = dict(guides, color=x)
        if v is not None:
            g["variance"] = v
        sp = b3_spatial(step)
        res = cross_filter(x, g, p, list(sp), factors, spatial=sp, variance=v)
        x, v = res if v is not None else (res, None)
    return x if variance is None else (x, v)
