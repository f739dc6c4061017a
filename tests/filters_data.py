"""Small synthetic images and guides shared by the filter tests (non-square on purpose)."""

from __future__ import annotations

import numpy as np

H, W = 7, 9

# Parameter values that give weights well inside (0, 1) on the data below.
SCALAR_PARAMS = {
    "sigma_s": 1.3, "sigma_color": 0.35, "color_k": 0.8, "noise_std": 0.1, "sigma_l": 2.0,
    "sigma_n": 6.0, "sigma_depth": 0.08, "sigma_z": 1.5, "sigma_albedo": 0.3,
    "sigma_roughness": 0.25,
}


def make(seed=0, h=H, w=W):
    """(image (h, w, 3), guides dict) as float32 (objectid uint32)."""
    rng = np.random.default_rng(seed)
    x = rng.random((h, w, 3))
    n = np.array([0.0, 0.0, 1.0]) + 0.6 * rng.normal(size=(h, w, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    yy, xx = np.mgrid[0:h, 0:w]
    z = 2.0 + 0.05 * yy + 0.03 * xx + 0.02 * rng.random((h, w))
    z[:, w // 2:] += 0.5  # a depth discontinuity
    guides = {
        "normal": n,
        "depth": z[..., None],
        "variance": 0.02 * rng.random((h, w, 1)),
        "albedo": rng.random((h, w, 3)),
        "roughness": rng.random((h, w, 1)),
    }
    guides = {k: v.astype(np.float32) for k, v in guides.items()}
    guides["objectid"] = (xx > w // 3).astype(np.uint32)[..., None] + 70000
    return x.astype(np.float32), guides


def maps(params, seed=1, h=H, w=W):
    """Per-pixel (h, w) maps around the given scalars (x 0.5 .. 1.5)."""
    rng = np.random.default_rng(seed)
    return {k: (v * rng.uniform(0.5, 1.5, (h, w))).astype(np.float32) for k, v in params.items()}
