"""The recurrent denoising autoencoder as a temporal denoiser (``temporal.base.Temporal``):
``init(frame)`` gives the zero hidden state, ``step(state, frame)`` denoises one frame and
returns the next state, so ``temporal.filter_sequence(model, frames)`` runs a sequence as one
``lax.scan``. Saved and loaded like every denoiser (``jaxdenoise/models/rae.jdn``)."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxdenoise.denoiser import Denoised
from jaxdenoise.frame import Frame
from jaxdenoise.outliers import clamp_outliers
from jaxdenoise.pipeline import remodulate
from jaxdenoise.temporal.base import Temporal
from jaxdenoise.temporal.reproject import Geometry, reproject

from . import network
from .network import RAEConfig

__all__ = ["RAE", "History", "new_model", "pad_amounts", "geometry", "warp_history",
           "accumulate", "clamp_history", "guides", "frame_forward", "zero_carry",
           "denoise_sequence"]


def pad_amounts(h: int, w: int, multiple: int) -> tuple[int, int]:
    """Rows and columns to add (at the bottom and right) for multiples of ``multiple``."""
    return (-h) % multiple, (-w) % multiple


def _pad(x, ph: int, pw: int):
    """(..., H, W, C) padded at the bottom and right by edge replication."""
    pad = [(0, 0)] * (x.ndim - 3) + [(0, ph), (0, pw), (0, 0)]
    return jnp.pad(x, pad, mode="edge")


HISTORY_CAP = 32.0  # the longest history length fed to the network
OUTLIER_RADIUS = 3  # the window radius of ``RAEConfig.outlier_clamp`` (as KPCN's)


class History(NamedTuple):
    """What ``RAEConfig.history`` carries from frame to frame, per batch element: the
    accumulated noisy illumination (N, H, W, 3; ``accumulate``), its history length (N, H, W)
    and the frame's geometry (N, H, W, GEOMETRY): depth (far depth at a miss), normal, object
    id."""
    illum: jax.Array
    length: jax.Array
    geometry: jax.Array


GEOMETRY = 5


def geometry(depth, normal, objectid=None):
    """(..., H, W, GEOMETRY) geometry planes of ``History`` from a frame's depth (..., 1),
    normal (..., 3) and object id (..., 1; zeros where absent)."""
    z = jnp.where(jnp.isfinite(depth), depth, 1e10).astype(jnp.float32)
    oid = jnp.zeros_like(z) if objectid is None else jnp.asarray(objectid, jnp.float32)
    return jnp.concatenate([z, jnp.asarray(normal, jnp.float32), oid], -1)


def _as_geometry(g) -> Geometry:
    return Geometry(g[..., :1], g[..., 1:4], g[..., 4:5])


def warp_history(hist: History, geom, motion):
    """The previous frame's output fetched along ``motion`` (N, H, W, 2) with SVGF's
    consistency tests (``temporal.reproject``) against this frame's geometry (N, H, W,
    GEOMETRY): (illumination (N, H, W, 3), history length (N, H, W), valid (N, H, W))."""
    def one(illum, length, g_prev, g, m):
        r = reproject(illum, length, _as_geometry(g_prev), _as_geometry(g), m)
        return r.values, r.history_len, r.valid
    return jax.vmap(one)(hist.illum, hist.length, hist.geometry, geom, motion)


def zero_history(n: int, h: int, w: int, dtype=jnp.float32) -> History:
    """The history of a first frame: length 0 everywhere, so nothing is fetched."""
    return History(jnp.zeros((n, h, w, 3), dtype), jnp.zeros((n, h, w), dtype),
                   jnp.zeros((n, h, w, GEOMETRY), dtype))


def illumination(log_illum):
    """The network's output log(1 + E) as illumination E >= 0."""
    return jnp.maximum(jnp.expm1(log_illum), 0.0)


def guides(geom):
    """The guides of guided kernels (``kpcn.apply``) from ``History`` geometry (N, H, W,
    GEOMETRY): KPCN's (``kpcn.inputs.guide_planes``: the normal and the log depth, relative
    depth differences, with its miss rule)."""
    from jaxdenoise.kpcn.inputs import guide_dict, guide_planes

    return guide_dict(guide_planes(geom[..., :1], geom[..., 1:4]))


def output_illumination(config: RAEConfig, out, image, geom=None):
    """The frame's illumination (N, H, W, 3) from the network's output (N, H, W, config.n_out):
    the direct output as ``illumination``, or ``image`` (N, H, W, 3: the noisy illumination, or
    with ``config.history`` its temporal accumulation) filtered with the predicted kernels
    (``kpcn.apply.apply_kernels``: a softmax over each 5x5 neighbourhood, level i dilated 2^i,
    of the logits soft-clamped as KPCN's), which keeps the output within the range of the
    inputs it averages; with ``config.guided`` the kernels are guided by ``guides(geom)``.
    """
    out = out[..., :config.n_spatial]
    if not config.kernels:
        return illumination(out)
    from jaxdenoise.kpcn.apply import apply_kernels, bound_logits

    n, h, w, _ = out.shape
    kk = network.KERNEL ** 2
    z = jnp.moveaxis(out.reshape(n, h, w, config.kernels, config.per_level), (1, 2), (3, 4))
    logits = bound_logits(z[:, :, :kk])
    if not config.guided:
        return jax.vmap(lambda im, zl: apply_kernels(im, zl, network.KERNEL))(image, logits)
    bandwidths = jax.nn.softplus(z[:, :, kk:]) + config.guide_floor
    return jax.vmap(lambda im, zl, bw, g: apply_kernels(im, zl, network.KERNEL, True, bw, g))(
        image, logits, bandwidths, guides(geom))


def clamp_history(warped, noisy, objectid, radius: int):
    """The warped history (N, H, W, 3) bounded above by the maximum of this frame's noisy
    illumination (N, H, W, 3) over each pixel's (2 radius + 1)^2 window, among the pixels of
    its object id (N, H, W): the colour clamp of temporal antialiasing (Karis 2014, "High
    Quality Temporal Supersampling"), on the same surface only and one-sided, because at 1-2
    spp a window's minimum is mostly 0 while its maximum still bounds the true value. It
    removes what the history keeps of a firefly or of a light's moving edge once this frame's
    samples around the pixel no longer show it."""
    n, h, w, _ = noisy.shape
    r = radius
    im = jnp.pad(noisy, ((0, 0), (r, r), (r, r), (0, 0)))
    oid = jnp.pad(objectid, ((0, 0), (r, r), (r, r)), constant_values=-1.0)
    bound = noisy
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            same = (oid[:, dy:dy + h, dx:dx + w] == objectid)[..., None]
            bound = jnp.maximum(bound, jnp.where(same, im[:, dy:dy + h, dx:dx + w], 0.0))
    return jnp.minimum(warped, bound)


def accumulate(noisy, warped, length, valid, z):
    """Temporal accumulation of the noisy illumination (N, H, W, 3) with the warped history
    (N, H, W, 3), as SVGF integrates colour (Schied et al. 2017, Eq. 1): acc = a warped +
    (1 - a) noisy, with the history's weight a = sigmoid(z + log n) learnt around the running
    mean's n / (n + 1) (z = 0), n the reprojected history length, and a = 0 where the
    reprojection failed. Returns (acc, the history length of acc)."""
    a = jax.nn.sigmoid(z + jnp.log(jnp.maximum(length, 1e-6))) * valid
    acc = a[..., None] * warped + (1.0 - a[..., None]) * noisy
    return acc, jnp.where(valid, jnp.minimum(length + 1.0, HISTORY_CAP), 1.0)


def frame_forward(weights: dict, config: RAEConfig, carry: tuple, x, geom=None, motion=None):
    """One frame of a batch: carry (hidden states at the padded size, ``History`` or None), x
    (N, H, W, N_IN) inputs, with ``config.history`` the frame's geometry (N, H, W, GEOMETRY)
    and motion (N, H, W, 2) -> (next carry, illumination (N, H, W, 3)).

    With history the network also reads the previous frame's accumulation warped to this
    frame, its last output channel sets the weight of that history in this frame's
    accumulation (``accumulate``), and the predicted kernels filter the accumulation: SVGF's
    order (integrate in time, then filter in space) with a learnt blend and learnt kernels.
    The accumulation, not the filtered output, is what the next frame fetches, so no pixel is
    filtered twice. ``config.outlier_clamp`` clamps the frame's fireflies before anything reads
    it, and ``config.history_clamp`` bounds the warped history (``clamp_history``), so that
    neither a firefly nor the edge of a moving light lingers in the accumulation."""
    hidden, hist = carry
    n, h, w, _ = x.shape
    image = illumination(x[..., :3])
    if config.outlier_clamp > 0:
        image = jax.vmap(lambda im: clamp_outliers(im, config.outlier_clamp, OUTLIER_RADIUS)[0])(
            image)
        x = jnp.concatenate([jnp.log1p(image), x[..., 3:]], -1)
    inp = x
    if config.history:
        warped, length, valid = warp_history(hist, geom, motion)
        if config.history_clamp:
            warped = clamp_history(warped, image, geom[..., 4], config.history_clamp)
        inp = jnp.concatenate([x, network.history_features(warped, length)], -1)
    hidden, out = network.cell(weights, config, hidden,
                               _pad(inp, *pad_amounts(h, w, config.multiple)))
    out = out[:, :h, :w]
    if config.history:
        image, length = accumulate(image, warped, length, valid, out[..., -1])
        hist = History(image, length, geom)
    return (hidden, hist), output_illumination(config, out, image, geom)


def zero_carry(config: RAEConfig, n: int, h: int, w: int, dtype=jnp.float32) -> tuple:
    """The carry of ``frame_forward`` before a first frame of size (h, w)."""
    ph, pw = pad_amounts(h, w, config.multiple)
    hist = zero_history(n, h, w, dtype) if config.history else None
    return network.zero_state(config, n, h + ph, w + pw, dtype), hist


class RAE(Temporal):
    """weights (``network.init``'s dict), config (``RAEConfig``, static)."""

    description = ("recurrent denoising autoencoder (Chaitanya et al. 2017): a U-Net with a "
                   "hidden state per encoder level, on demodulated illumination, normal, depth "
                   "and roughness")
    weights: dict
    config: RAEConfig = eqx.field(static=True)

    @property
    def needs(self) -> tuple:
        return ("albedo", "normal", "depth", "roughness") + (
            ("motion",) if self.config.history else ())

    def parameters(self) -> dict:
        return {}

    def replace(self, **kw) -> "RAE":
        return dataclasses.replace(self, **kw)

    def init(self, frame: Frame) -> tuple:
        """The carry of a first frame of ``frame``'s size (``zero_carry``)."""
        return zero_carry(self.config, 1, *frame.color.shape[:2])

    def step(self, state: tuple, frame: Frame) -> tuple[tuple, Denoised]:
        """(state, frame) -> (next state, the frame's denoised colour: the predicted
        illumination remodulated by the frame's albedo)."""
        self.check(frame)
        x = network.features(jnp.asarray(frame.color), jnp.asarray(frame.albedo),
                             jnp.asarray(frame.normal), jnp.asarray(frame.depth),
                             jnp.asarray(frame.roughness))[None]
        geom = motion = None
        if self.config.history:
            geom = geometry(jnp.asarray(frame.depth), frame.normal, frame.objectid)[None]
            motion = jnp.asarray(frame.motion, jnp.float32)[None]
        state, illum = frame_forward(self.weights, self.config, state, x, geom, motion)
        return state, Denoised(remodulate(illum[0], jnp.asarray(frame.albedo)))


def new_model(key, config: RAEConfig = RAEConfig()) -> RAE:
    return RAE(network.init(key, config), config)


def denoise_sequence(weights: dict, config: RAEConfig, x, albedo, geom=None, motion=None):
    """Batched training core: x (N, T, H, W, N_IN) inputs, albedo (N, T, H, W, 3), with
    ``config.history`` geometry (N, T, H, W, GEOMETRY) and motion (N, T, H, W, 2) -> (N, T, H,
    W, 3) denoised colour, the carry of ``frame_forward`` taken over T by ``lax.scan`` from
    ``zero_carry``."""
    n, _, h, w, _ = x.shape
    t_first = lambda a: None if a is None else jnp.swapaxes(a, 0, 1)  # noqa: E731

    def body(carry, xs):
        return frame_forward(weights, config, carry, *xs)

    _, illum = jax.lax.scan(body, zero_carry(config, n, h, w, x.dtype),
                            (t_first(x), t_first(geom), t_first(motion)))
    return remodulate(jnp.swapaxes(illum, 0, 1), albedo)
