"""Counter-based random numbers keyed by (seed, pixel, sample, dimension).

Every random number of a render is a pure function of its key: ``splitmix64`` (Steele, Lea and
Flood, "Fast splittable pseudorandom number generators", OOPSLA 2014) used as a hash of a
counter. No generator state is carried between calls, so a render is reproducible whatever the
batching or threading, and renders with different seeds are independent streams.

One 64-bit hash gives two 24-bit float32 uniforms (``uniform2``) or three 21-bit ones
(``uniform3``), so a 2-D or 3-D sample costs one hash.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_S40, _S8, _S43, _S22, _S1 = (np.uint64(s) for s in (40, 8, 43, 22, 1))
_LOW21 = np.uint64(0x1FFFFF)
_INV21 = np.float32(1.0 / (1 << 21))
_LOW24 = np.uint64(0xFFFFFF)
_INV24 = np.float32(1.0 / (1 << 24))


def mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a bijective avalanche of uint64 values (array in, new array out)."""
    z = z ^ (z >> _S30)
    z *= _M1
    z ^= z >> _S27
    z *= _M2
    z ^= z >> _S31
    return z


def path_keys(seed: int, pixel: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """uint64 key of each (seed, pixel, sample) path; pixel and sample are integer arrays."""
    base = mix64(np.array([seed], np.uint64) * _GOLDEN + _GOLDEN)
    k = mix64(base ^ pixel.astype(np.uint64))
    return mix64(k ^ (sample.astype(np.uint64) * _M1 + _GOLDEN))


def uniform2(keys: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Two float32 uniforms in [0, 1) for counter ``dim`` of each key: ((n,), (n,))."""
    z = mix64(keys + np.uint64((dim + 1) * 0x9E3779B97F4A7C15 % (1 << 64)))
    hi = (z >> _S40).astype(np.float32) * _INV24
    lo = ((z >> _S8) & _LOW24).astype(np.float32) * _INV24
    return hi, lo


def uniform3(keys: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Three float32 uniforms in [0, 1) (21 bits each) for counter ``dim`` of each key."""
    z = mix64(keys + np.uint64((dim + 1) * 0x9E3779B97F4A7C15 % (1 << 64)))
    return tuple(((z >> s) & _LOW21).astype(np.float32) * _INV21 for s in (_S43, _S22, _S1))
