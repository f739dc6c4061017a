"""Denoising samples, not pixels: a layer-embedding denoiser after Munkberg and Hasselgren 2020
("Neural Denoising with Layer Embeddings", EGSR), on a Frame's per-sample features.

1. Embed: per sample s of pixel p, a small MLP shared by all samples reads the sample's
   features (``sample_features``: its demodulated radiance, albedo, normal, relative depth,
   roughness, position in the pixel, miss flag) and gives an embedding e_s (``embedding``
   values); the pixel's mean embedding is its context.
2. Partition: one linear layer of (e_s, the pixel's mean embedding) gives K logits per sample,
   w_sk = softmax_k: every sample's layer weights sum to one.
3. Splat: per pixel and layer, R_k = mean_s w_sk L_s (L_s: the sample's radiance / the pixel's
   albedo) and A_k = mean_s w_sk (the layer's share of the samples).
4. Filter: a kernel predictor (the KPCN U-Net, ``kpcn.network``) reads the mean embedding and
   the shares A_k and predicts per layer softmax-normalised kernels (levels of k x k taps
   dilated 2^i, ``kpcn.apply``: the library's weighted sum); each layer's (R_k, A_k) is
   filtered with its own kernels.
5. Composite (``composite``): per layer the filtered mean light m_k = K_k(R_k) / K_k(A_k), a
   weighted mean of the sample lights near the pixel, so bounded by them; out = sum_k A_k m_k
   / sum_k A_k over the layers with K_k(A_k) > 0, the pixel's own shares weighing the layers,
   remodulated by the pixel's albedo (the paper composites its layers front to back with
   alpha blending instead; this needs no layer order). With identity kernels it is the pixel
   mean of the samples, since every sample's weights sum to one over the layers. (A single
   ratio sum_k K_k(R_k) / sum_k K_k(A_k) is not bounded: kernels of two layers that each
   avoid their layer's samples give a denominator near zero, which the image borders, never
   inside a crop's loss, show.)

K (``LayerConfig.layers``) is any number >= 1: the predictor's output layer gives
kernels for K images (``network.forward(..., parts=K)``); K = 1 is a pixel kernel predictor
on the samples' embeddings. The shipped model's K, embedding and kernel sizes are chosen by
the measurement in ``studies/results/layer_embedding_training.md``. Splatting by learned weights lets the samples of a
pixel that a silhouette cuts go to different layers, each filtered with kernels that keep to
its side.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tracer.integrator import MISS_DEPTH

from ..denoiser import Denoised, Denoiser
from ..frame import Frame, sample_slices
from ..kpcn import network
from ..kpcn.network import KPCNConfig
from ..pipeline import demodulate, remodulate

__all__ = ["LAYERS", "N_SAMPLE_FEATURES", "LayerConfig", "LayerEmbedding", "composite", "embed",
           "layer_config",
           "new_model",
           "partition", "sample_features", "splat"]

LAYERS = 2  # K of the default configuration
N_SAMPLE_FEATURES = 14
COVER_EPS = 1e-4  # a layer whose K_k(A_k) is below this has no samples near the pixel


@dataclasses.dataclass(frozen=True)
class LayerConfig:
    """Static configuration: hidden (widths of the per-sample MLP's hidden layers), embedding
    (E, values per sample), kernels (the predictor: a ``KPCNConfig`` whose n_in is E + K),
    layers (K)."""
    hidden: tuple[int, ...] = (32, 32)
    embedding: int = 16
    kernels: KPCNConfig = KPCNConfig(16 + LAYERS, unet=(16, 32, 64), k=5, levels=3)
    layers: int = LAYERS


def layer_config(layers: int = LAYERS, embedding: int = 16, hidden: tuple[int, ...] = (32, 32),
                 unet: tuple[int, ...] = (16, 32, 64), k: int = 5, levels: int = 3) -> LayerConfig:
    """A consistent ``LayerConfig``: the predictor's n_in is embedding + layers."""
    return LayerConfig(tuple(hidden), embedding,
                       KPCNConfig(embedding + layers, unet=tuple(unet), k=k, levels=levels), layers)


def sample_features(samples, albedo):
    """(H, W, S, 19) Frame.samples and the pixels' albedo (H, W, 3) -> (H, W, S,
    N_SAMPLE_FEATURES) per-sample inputs, local and unit-free: log(1 + radiance / albedo),
    albedo, normal, log depth minus the pixel's mean log depth (0 for misses), roughness,
    position in the pixel - 1/2, miss flag."""
    sl = sample_slices()
    x = jnp.asarray(samples)
    a = jnp.asarray(albedo)[:, :, None]
    light, _ = demodulate(jnp.maximum(x[..., sl["color"]], 0.0), a)
    depth = x[..., sl["depth"]]
    missed = (depth >= 0.999 * MISS_DEPTH) | (depth <= 0)
    logd = jnp.where(missed, 0.0, jnp.log(jnp.where(missed, 1.0, depth)))
    hits = jnp.maximum(jnp.sum(~missed, axis=2, keepdims=True), 1)
    rel = jnp.where(missed, 0.0, logd - jnp.sum(logd, axis=2, keepdims=True) / hits)
    return jnp.concatenate([jnp.log1p(light), x[..., sl["albedo"]], x[..., sl["normal"]], rel,
                            x[..., sl["roughness"]], x[..., sl["offset"]] - 0.5,
                            missed.astype(x.dtype)], axis=-1)


def embed(mlp: dict, x):
    """The per-sample MLP: (..., N_SAMPLE_FEATURES) -> (..., E) embeddings (ReLU hidden
    layers, linear output)."""
    n = len(mlp) // 2 - 1
    for i in range(n):
        x = jax.nn.relu(x @ mlp[f"w{i}"] + mlp[f"b{i}"])
    return x @ mlp[f"w{n}"] + mlp[f"b{n}"]


def partition(weights: dict, emb):
    """Layer weights (H, W, S, K), summing to 1 over K, from the embeddings (H, W, S, E) and
    their pixel means: softmax of one linear layer ``weights`` (w (2E, K), b (K,))."""
    context = jnp.broadcast_to(jnp.mean(emb, axis=2, keepdims=True), emb.shape)
    z = jnp.concatenate([emb, context], axis=-1) @ weights["w"] + weights["b"]
    return jax.nn.softmax(z, axis=-1)


def splat(light, weights):
    """Eq. 2: light (H, W, S, 3) and layer weights (H, W, S, K) -> per layer (K, H, W, 4): the
    weighted sample mean of the light R_k and the layer's share A_k."""
    r = jnp.einsum("hwsk,hwsc->khwc", weights, light) / light.shape[2]
    a = jnp.moveaxis(jnp.mean(weights, axis=2), -1, 0)[..., None]
    return jnp.concatenate([r, a], axis=-1)


def composite(filtered, shares):
    """Step 5: filtered layers (K, H, W, 4) (K_k(R_k), K_k(A_k)) and the pixels' own shares
    A_k (K, H, W, 1) -> (H, W, 3) sum_k A_k m_k / sum_k A_k, m_k = K_k(R_k) / K_k(A_k), over
    the layers with K_k(A_k) > COVER_EPS (0 where there is none)."""
    cover = filtered[..., 3:]
    ok = cover > COVER_EPS
    mean = jnp.where(ok, filtered[..., :3] / jnp.maximum(cover, COVER_EPS), 0.0)
    a = jnp.where(ok, shares, 0.0)
    total = jnp.sum(a, axis=0)
    return jnp.where(total > COVER_EPS, jnp.sum(a * mean, axis=0) / jnp.maximum(total, COVER_EPS),
                     0.0)


class LayerEmbedding(Denoiser):
    """mlp (the per-sample network's weights: w<i> (in, out), b<i>), split (the partition's
    linear layer: w, b), kernels (the predictor's, ``kpcn.network``), config."""

    needs = ("albedo", "samples")
    description = ("layer embeddings (Munkberg and Hasselgren 2020): samples embedded, splatted "
                   "into layers, each filtered by its own predicted kernels, composited")
    mlp: dict
    split: dict
    kernels: dict
    config: LayerConfig = eqx.field(static=True)

    @property
    def reach(self) -> int:
        """The predictor's receptive radius (``network.receptive_radius``) plus the kernels'
        (level i: (k // 2) 2^i); the sample features read their own pixel only."""
        cfg = self.config.kernels
        return network.receptive_radius(cfg) + sum((cfg.k // 2) * 2 ** i
                                                   for i in range(cfg.levels))

    @property
    def align(self) -> int:
        return self.config.kernels.align

    def parameters(self) -> dict:
        return {}

    def __call__(self, frame: Frame) -> Denoised:
        """The denoised colour of ``frame`` (needs albedo and samples)."""
        self.check(frame)
        albedo = jnp.asarray(frame.albedo)
        samples = jnp.asarray(frame.samples)
        emb = embed(self.mlp, sample_features(samples, albedo))
        w = partition(self.split, emb)
        light, _ = demodulate(samples[..., sample_slices()["color"]], albedo[:, :, None])
        layers = splat(light, w)                                         # (K, H, W, 4)
        x = jnp.concatenate([jnp.mean(emb, axis=2), jnp.moveaxis(layers[..., 3], 0, -1)], -1)
        cfg = self.config.kernels
        raw = network.forward(self.kernels, x[None], cfg, self.config.layers)[0]
        filt = network.filter_images(layers, raw, cfg)                   # (K, H, W, 4)
        return Denoised(remodulate(composite(filt, layers[..., 3:]), albedo))


def _normal(rng: np.random.Generator, shape, std: float) -> jax.Array:
    return jnp.asarray(rng.normal(size=shape) * std, jnp.float32)


def new_model(seed: int = 0, config: LayerConfig = LayerConfig()) -> LayerEmbedding:
    """Fresh weights from ``seed``: He-normal layers (the partition's of variance 1 / fan-in),
    zero biases, the predictor's output layer small (near box kernels at the start, as
    ``kpcn.network.init``). Drawn with numpy, which compiles nothing (``jax.random`` compiles
    a program per weight shape)."""
    k_layers = config.layers
    if k_layers < 1:
        raise ValueError(f"layers must be >= 1, got {k_layers}")
    if config.kernels.n_in != config.embedding + k_layers:
        raise ValueError(f"the kernel predictor reads embedding + {k_layers} = "
                         f"{config.embedding + k_layers} inputs, its n_in is "
                         f"{config.kernels.n_in}")
    if config.kernels.guided or config.kernels.blend:
        raise ValueError("the layers' kernel predictor is unguided and unblended")
    rng = np.random.default_rng(seed)
    sizes = (N_SAMPLE_FEATURES,) + tuple(config.hidden) + (config.embedding,)
    mlp = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        mlp[f"w{i}"], mlp[f"b{i}"] = _normal(rng, (a, b), np.sqrt(2 / a)), jnp.zeros(b)
    e = config.embedding
    split = {"w": _normal(rng, (2 * e, k_layers), np.sqrt(1 / e)), "b": jnp.zeros(k_layers)}
    # the predictor's weight names and shapes, without running its initialisation
    shapes = jax.eval_shape(lambda k: network.init(k, config.kernels), jax.random.PRNGKey(0))
    n = network.output_layer(config.kernels)
    out = k_layers * config.kernels.per_part  # the output layer: kernels for K images
    shapes = dict(shapes, **{f"w{n}": shapes[f"w{n}"].shape[:3] + (out,), f"b{n}": (out,)})
    kernels = {}
    for name, s in sorted(shapes.items()):  # w: (kh, kw, in, out) HWIO
        s = getattr(s, "shape", s)
        std = 0.01 if name == f"w{n}" else np.sqrt(2 / np.prod(s[:-1]))
        kernels[name] = _normal(rng, s, std) if name[0] == "w" else jnp.zeros(s)
    return LayerEmbedding(mlp, split, kernels, config)
