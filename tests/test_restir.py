"""NEE, RIS and ReSTIR DI converge to the same direct light (unbiased forms) on a small scene.

The scene is analytic so the test needs no tracer: a 16 x 16 grid of floor points (z = 0)
under 64 small down-facing triangle lights of varied power (z = 1) and a square occluder at
z = 0.5. Estimates from independent samples (or independent reservoir chains) are compared
per pixel and as image means by z-scores.
"""

import numpy as np
import pytest

from tracer import restir as rs
from tracer.light_select import LightSet

H = W = 16
CHAINS = 48


def _lights():
    rng = np.random.default_rng(5)
    c = np.stack(np.meshgrid(np.linspace(-0.4, 1.4, 8), np.linspace(-0.4, 1.4, 8)), -1)
    c = c.reshape(-1, 2)
    s = rng.uniform(0.03, 0.08, len(c))[:, None]
    z = np.ones((len(c), 1))
    # clockwise seen from above, so e1 x e2 points down (-z), towards the floor
    tris = np.stack([np.hstack([c, z]), np.hstack([c + [0, 1] * s, z]), np.hstack([c + [1, 0] * s, z])],
                    axis=1)
    le = np.exp(rng.uniform(np.log(0.2), np.log(40.0), len(c)))[:, None] * [1.0, 0.8, 0.6]
    return LightSet(tris, le)


def _points(n_chains):
    g = (np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 2) + 0.5) / W
    p = np.tile(np.hstack([g, np.zeros((H * W, 1))]), (n_chains, 1))
    n = len(p)
    up = np.tile([0.0, 0.0, 1.0], (n, 1))
    return rs.ShadingPoints(p, up, up, np.full((n, 3), 0.6), np.ones(n), np.ones(n, bool))


def _visible(p, n, x, nx):
    """Square occluder [0.3, 0.7] x [0.2, 0.6] at z = 0.5."""
    dz = x[:, 2] - p[:, 2]
    t = (0.5 - p[:, 2]) / np.where(dz != 0, dz, 1.0)  # dz = 0 only for empty reservoirs
    q = p + t[:, None] * (x - p)
    inside = (q[:, 0] > 0.3) & (q[:, 0] < 0.7) & (q[:, 1] > 0.2) & (q[:, 1] < 0.6)
    return ~((t > 0) & (t < 1) & inside)


def _nee_stats(strategy, spp, seed):
    pts, lights, rng = _points(spp), _lights(), np.random.default_rng(seed)
    y = rs.nee(pts, lights, strategy, rng, _visible).reshape(spp, H * W, 3)
    return y


@pytest.fixture(scope="module")
def reference():
    """Uniform light selection, many samples: per-pixel mean and standard error (N, 3)."""
    y = _nee_stats("uniform", 4096, 0)
    return y.mean(0), y.std(0) / np.sqrt(len(y)), y


def _compare(y, reference):
    """Per-pixel and image-mean z-scores of estimates y (K, N, 3) against the reference."""
    m_ref, se_ref, y_ref = reference
    m, se = y.mean(0), y.std(0) / np.sqrt(len(y))
    z_pix = (m - m_ref) / np.sqrt(se ** 2 + se_ref ** 2 + 1e-30)
    img, img_ref = y.mean(axis=(1, 2)), y_ref.mean(axis=(1, 2))  # one value per sample/chain
    z_img = (img.mean() - img_ref.mean()) / np.sqrt(img.var() / len(img) + img_ref.var() / len(img_ref))
    rel_bias = img.mean() / img_ref.mean() - 1
    return z_pix, z_img, rel_bias


def _ok(z_pix, z_img):
    assert abs(z_img) < 4, z_img
    assert np.mean(z_pix ** 2) < 2.0, np.mean(z_pix ** 2)
    assert np.abs(z_pix).max() < 6, np.abs(z_pix).max()


def test_power_selection_and_ris_match_uniform(reference):
    _ok(*_compare(_nee_stats("power", 1024, 1), reference)[:2])
    pts, lights, rng = _points(256), _lights(), np.random.default_rng(2)
    y = rs.shade(pts, rs.ris(pts, lights, 4, "power", rng), lights, _visible)
    _ok(*_compare(y.reshape(256, H * W, 3), reference)[:2])


def _restir(unbiased, frames=3, seed=3, **kw):
    cfg = rs.ReSTIRConfig(radius=6.0, unbiased=unbiased, **kw)
    r = rs.ReSTIR(cfg, (H, W), CHAINS)
    pts, lights, rng = _points(CHAINS), _lights(), np.random.default_rng(seed)
    for _ in range(frames):
        y = r.frame(pts, lights, rng, _visible)
    return y.reshape(CHAINS, H * W, 3), r


def test_unbiased_restir_matches_uniform(reference):
    y, r = _restir(unbiased=True)
    z_pix, z_img, rel = _compare(y, reference)
    _ok(z_pix, z_img)
    # reuse really happened: temporal + 2 spatial passes grow M far beyond the 32 candidates
    assert np.median(r.prev[0].M) > 32 * 6


def test_biased_restir_bias_is_measured(reference):
    """The biased form darkens near the occluder's shadow edges; measure how much."""
    y, _ = _restir(unbiased=False)
    z_pix, z_img, rel = _compare(y, reference)
    print(f"biased ReSTIR DI: relative bias of the image mean {rel:+.4f} (z = {z_img:+.1f})")
    # Visibility differs between neighbours and Z = sum M counts inputs whose samples are
    # shadowed, so the biased form darkens: -12% after one frame of spatial reuse and -18%
    # after three frames with temporal reuse here, where most pixels are in penumbra.
    assert -0.3 < rel < 0 and z_img < -4


def test_restir_rejects_wrong_point_count():
    r = rs.ReSTIR(rs.ReSTIRConfig(), (H, W), 2)
    with pytest.raises(ValueError, match="points"):
        r.frame(_points(1), _lights(), np.random.default_rng(0), _visible)
