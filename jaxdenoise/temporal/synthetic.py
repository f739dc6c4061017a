"""Synthetic camera-motion sequences with exact motion vectors and exact references (numpy).

A 2.5D scene: a textured background plane at depth ``z_bg`` and a textured disc at ``z_fg``,
seen by a camera translating sideways, at a constant speed or swaying back and forth. A layer
at depth z moves on screen by (camera displacement) / z pixels (parallax), so the disc slides
over the background and uncovers it behind itself (disocclusions at its trailing edge). Everything is evaluated analytically at the pixel
centres: motion vectors are exact and the noise-free image is the per-frame reference.

Noise imitates Monte Carlo noise on the illumination: ``color = albedo * illum * (1 + s n)``
with one standard normal ``n`` per pixel and frame, so ``variance.Y = (s * luminance)^2``.
"""

from __future__ import annotations

import numpy as np

from ..frame import Frame

__all__ = ["layered_sequence", "LUMA"]

LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709 luminance weights


def _albedo_bg(u, v):
    a = 0.45 + 0.25 * np.sin(0.35 * u) * np.cos(0.27 * v)
    return np.stack([a, 0.8 * a + 0.1, 0.6 - 0.3 * a], -1)


def _albedo_fg(u, v):
    stripes = 0.5 + 0.3 * np.sin(0.9 * (u + v))  # band-limited: point samples do not alias
    return np.stack([0.9 * stripes, 0.3 + 0.0 * u, 0.2 + 0.0 * u], -1)


def layered_sequence(frames: int, height: int = 32, width: int = 32, *, pan: float = 5.0,
                     z_bg: float = 10.0, z_fg: float = 4.0, radius: float | None = None,
                     noise: float = 0.5, seed: int = 0, period: float | None = None):
    """Render ``frames`` frames of the two-layer scene.

    Args:
      frames: number of frames.
      height, width: image size.
      pan: camera translation per frame; the background moves ``pan / z_bg`` px per frame,
        the disc ``pan / z_fg``. ``pan=0`` gives a static camera.
      period: None for a constant speed; else the camera sways sinusoidally with this period
        (in frames) and a peak speed of ``pan`` per frame.
      z_bg, z_fg: depths of the background and the disc.
      radius: disc radius in pixels (default a quarter of the smaller side).
      noise: relative noise level ``s``.
      seed: noise seed.

    Returns:
      (noisy, reference): two lists of ``Frame``; ``noisy`` has color, albedo, normal, depth,
      variance, motion and objectid; ``reference`` has the noise-free colour and the same
      guides and motion.
    """
    rng = np.random.default_rng(seed)
    radius = min(height, width) / 4 if radius is None else radius
    ii, jj = np.meshgrid(np.arange(height, dtype=np.float64),
                         np.arange(width, dtype=np.float64), indexing="ij")
    cy, cx0 = (height - 1) / 2, (width - 1) / 2

    def camera(t):  # camera x position; a sway starts at 0 with speed ``pan``
        if period is None:
            return pan * t
        return pan * period / (2 * np.pi) * np.sin(2 * np.pi * t / period)

    # the disc is centred on screen at the middle of the path
    c_mid = 0.5 * (max(camera(t) for t in range(frames)) + min(camera(t) for t in range(frames)))
    noisy, refs = [], []
    for t in range(frames):
        # screen position = content position + shift(t); the camera moves to +x, so content
        # slides to -x.
        s_bg, s_fg = -camera(t) / z_bg, -camera(t) / z_fg
        u_bg, u_fg = jj - s_bg, jj - s_fg
        fg = (u_fg - cx0 - c_mid / z_fg) ** 2 + (ii - cy) ** 2 <= radius ** 2
        albedo = np.where(fg[..., None], _albedo_fg(u_fg, ii), _albedo_bg(u_bg, ii))
        illum = np.where(fg, 2.0 - 0.02 * ii, 1.0 + 0.5 * ii / height)[..., None]
        clean = (albedo * illum).astype(np.float32)
        lum = clean @ LUMA
        n = rng.standard_normal((height, width, 1))
        color = (clean * (1 + noise * n)).astype(np.float32)
        normal = np.where(fg[..., None], np.array([0.0, 0.6, 0.8]), np.array([0.0, 0.0, 1.0]))
        depth = np.where(fg, z_fg, z_bg)[..., None]
        dc = camera(t) - camera(t - 1)
        step = np.where(fg, dc / z_fg, dc / z_bg)
        # previous screen position = current - per-frame shift of the layer (shift is -pan/z)
        motion = np.stack([step, np.zeros_like(step)], -1) if t > 0 else np.zeros((height, width, 2))
        guides = dict(albedo=albedo.astype(np.float32), normal=normal.astype(np.float32),
                      depth=depth.astype(np.float32),
                      objectid=np.where(fg, 2, 1).astype(np.uint32)[..., None])
        guides["motion"] = motion.astype(np.float32)
        noisy.append(Frame(color=color, variance=((noise * lum) ** 2)[..., None].astype(np.float32),
                           **guides))
        refs.append(Frame(color=clean, **guides))
    return noisy, refs
