"""Synthetic camera-motion sequences with exact motion vectors and exact references (numpy).

A 2.5D scene: a textured background plane at depth ``z_bg`` and a textured foreground at
``z_fg`` (a disc, or a fence of vertical bars), seen by a camera translating sideways, at a
constant speed or swaying back and forth. A layer at depth z moves on screen by (camera
displacement) / z pixels (parallax), so the foreground slides over the background and uncovers
it behind itself (disocclusions at its trailing edges; a fence makes one per bar). Everything
is evaluated analytically at the pixel centres (or, for a supersampled reference, on a grid
inside each pixel): motion vectors are exact and the noise-free image is the per-frame
reference.

Noise imitates Monte Carlo noise on the illumination: ``color = albedo * illum * (1 + s n)``
with one standard normal ``n`` per pixel and frame, so ``variance.Y = (s * luminance)^2``.
"""

from __future__ import annotations

import numpy as np

from ..frame import Frame
from ..color import LUMA_F32 as LUMA

__all__ = ["layered_sequence", "LUMA"]


def _albedo_bg(u, v):
    a = 0.45 + 0.25 * np.sin(0.35 * u) * np.cos(0.27 * v)
    return np.stack([a, 0.8 * a + 0.1, 0.6 - 0.3 * a], -1)


def _albedo_fg(u, v):
    stripes = 0.5 + 0.3 * np.sin(0.9 * (u + v))  # band-limited: point samples do not alias
    return np.stack([0.9 * stripes, 0.3 + 0.0 * u, 0.2 + 0.0 * u], -1)


def layered_sequence(frames: int, height: int = 32, width: int = 32, *, pan: float = 5.0,
                     z_bg: float = 10.0, z_fg: float = 4.0, radius: float | None = None,
                     noise: float = 0.5, seed: int = 0, period: float | None = None,
                     bars: float | None = None, shading_speed: float = 0.0, jitter=None,
                     supersample: int = 1):
    """Render ``frames`` frames of the two-layer scene.

    Args:
      frames: number of frames.
      height, width: image size.
      pan: camera translation per frame; the background moves ``pan / z_bg`` px per frame,
        the disc ``pan / z_fg``. ``pan=0`` gives a static camera.
      period: None for a constant speed; else the camera sways sinusoidally with this period
        (in frames) and a peak speed of ``pan`` per frame.
      z_bg, z_fg: depths of the background and the disc.
      radius: disc radius in pixels (default a quarter of the smaller side); with ``bars``,
        the half-width of each bar.
      bars: None for the disc; else a fence of vertical bars, one every ``bars`` pixels.
      shading_speed: 0 for shading fixed on the surfaces; else the illumination of both layers
        is modulated by a wave ``1 + 0.4 sin(0.3 u - shading_speed t)`` travelling over each
        surface (u its horizontal surface coordinate; radians per frame): accumulated history
        goes stale, so too long a history shows as lag.
      noise: relative noise level ``s``.
      seed: noise seed.
      jitter: None or (frames, 2) camera jitter (x, y) in pixels: the noisy frame t and its
        guides are sampled at each pixel centre + jitter[t] (the tracer's convention), the
        motion vectors and the references stay those of the un-jittered pixel centres.
      supersample: the reference is the mean of supersample^2 point samples on a regular grid
        over each pixel (a box filter: the anti-aliased image); 1 = the point sample.

    Returns:
      (noisy, reference): two lists of ``Frame``; ``noisy`` has color, albedo, normal, depth,
      variance, motion and objectid; ``reference`` has the noise-free colour and the
      un-jittered guides and motion.
    """
    rng = np.random.default_rng(seed)
    radius = min(height, width) / 4 if radius is None else radius
    ii, jj = np.meshgrid(np.arange(height, dtype=np.float64),
                         np.arange(width, dtype=np.float64), indexing="ij")
    cy, cx0 = (height - 1) / 2, (width - 1) / 2
    jitter = np.zeros((frames, 2)) if jitter is None else np.asarray(jitter, np.float64)
    if jitter.shape != (frames, 2):
        raise ValueError(f"jitter must be ({frames}, 2), got shape {jitter.shape}")

    def camera(t):  # camera x position; a sway starts at 0 with speed ``pan``
        if period is None:
            return pan * t
        return pan * period / (2 * np.pi) * np.sin(2 * np.pi * t / period)

    # the foreground is centred on screen at the middle of the path
    c_mid = 0.5 * (max(camera(t) for t in range(frames)) + min(camera(t) for t in range(frames)))

    def sample(t, dx, dy):
        """Foreground mask, albedo and clean colour of frame t at (jj + dx, ii + dy)."""
        y = ii + dy
        # screen position = content position + shift(t); the camera moves to +x, so content
        # slides to -x.
        u_bg, u_fg = jj + dx + camera(t) / z_bg, jj + dx + camera(t) / z_fg
        u_c = u_fg - cx0 - c_mid / z_fg
        if bars is None:
            fg = u_c ** 2 + (y - cy) ** 2 <= radius ** 2
        else:
            fg = np.abs(u_c - bars * np.round(u_c / bars)) <= radius
        albedo = np.where(fg[..., None], _albedo_fg(u_fg, y), _albedo_bg(u_bg, y))
        illum = np.where(fg, 2.0 - 0.02 * y, 1.0 + 0.5 * y / height)
        if shading_speed:
            illum = illum * (1 + 0.4 * np.sin(0.3 * np.where(fg, u_fg, u_bg) - shading_speed * t))
        return fg, albedo, albedo * illum[..., None]

    def guides(fg, albedo):
        normal = np.where(fg[..., None], np.array([0.0, 0.6, 0.8]), np.array([0.0, 0.0, 1.0]))
        return dict(albedo=albedo.astype(np.float32), normal=normal.astype(np.float32),
                    depth=np.where(fg, z_fg, z_bg)[..., None].astype(np.float32),
                    objectid=np.where(fg, 2, 1).astype(np.uint32)[..., None])

    sub = (np.arange(supersample) + 0.5) / supersample - 0.5  # box filter of the reference
    noisy, refs = [], []
    for t in range(frames):
        fg0, albedo0, clean0 = sample(t, 0.0, 0.0)
        if supersample > 1:
            clean0 = np.mean([sample(t, dx, dy)[2] for dy in sub for dx in sub], axis=0)
        fg, albedo, clean = sample(t, *jitter[t]) if jitter[t].any() else (fg0, albedo0, clean0)
        # motion of the un-jittered pixel centre: previous position = current - the layer's
        # per-frame shift
        dc = camera(t) - camera(t - 1)
        step = np.where(fg0, dc / z_fg, dc / z_bg)
        motion = (np.stack([step, np.zeros_like(step)], -1) if t > 0
                  else np.zeros((height, width, 2))).astype(np.float32)
        n = rng.standard_normal((height, width, 1))
        color = (clean * (1 + noise * n)).astype(np.float32)
        variance = ((noise * (clean @ LUMA)) ** 2)[..., None].astype(np.float32)
        noisy.append(Frame(color=color, variance=variance, motion=motion, **guides(fg, albedo)))
        refs.append(Frame(color=clean0.astype(np.float32), motion=motion, **guides(fg0, albedo0)))
    return noisy, refs
