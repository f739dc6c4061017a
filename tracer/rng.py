"""Counter-based random numbers keyed by (seed, pixel, sample, dimension).

Every random number of a render is a pure function of its key: ``splitmix64`` (Steele, Lea and
Flood, "Fast splittable pseudorandom number generators", OOPSLA 2014) used as a hash of a
counter. No generator state is carried between calls, so a render is reproducible whatever the
batching or threading, and renders with different seeds are independent streams.

One 64-bit hash gives two 23-bit float32 uniforms (``uniform2``: the top 23 bits of its high
and of its low 32-bit word), so a 2-D sample costs one hash. The bits become a float without an
integer-to-float conversion: as the mantissa of a float in [1, 2) (exponent bits 0x3F8), minus
one, which is exact; three in-place uint32/float32 operations per uniform, faster than
converting (numpy converts uint64 to float slower still).
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)
_S32, _S9 = np.uint64(32), np.uint32(9)
_ONE_BITS = np.uint32(0x3F800000)  # the bits of 1.0f: exponent 0, mantissa 0


def mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser: a bijective avalanche of uint64 values (array in, new array out)."""
    return _mix64_inplace(z.copy())


def _mix64_inplace(z: np.ndarray) -> np.ndarray:
    """``mix64`` overwriting its argument (one temporary instead of three)."""
    t = z >> _S30
    z ^= t
    z *= _M1
    np.right_shift(z, _S27, out=t)
    z ^= t
    z *= _M2
    np.right_shift(z, _S31, out=t)
    z ^= t
    return z


def path_keys(seed: int, pixel: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """uint64 key of each (seed, pixel, sample) path; pixel and sample are integer arrays."""
    base = mix64(np.array([seed], np.uint64) * _GOLDEN + _GOLDEN)
    k = _mix64_inplace(base ^ pixel.astype(np.uint64))
    return _mix64_inplace(k ^ (sample.astype(np.uint64) * _M1 + _GOLDEN))


def frame_seed(seed: int, frame: int) -> int:
    """The seed of frame ``frame`` of a sequence: frame 0 keeps ``seed``; every later frame gets
    its own stream, so the frames of a ``--frames`` sequence have independent noise (temporal
    accumulation needs that) while a still render keeps the keys of its seed."""
    if frame == 0:
        return seed
    f = mix64(np.array([frame], np.uint64) * _M2 + _GOLDEN)
    return int(mix64(np.array([seed], np.uint64) ^ f)[0])


def uniform2(keys: np.ndarray, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Two float32 uniforms in [0, 1 - 2^-23] on a 2^-23 grid for counter ``dim`` of each key:
    ((n,), (n,)), from the high and the low 32-bit word of one hash."""
    z = _mix64_inplace(keys + np.uint64((dim + 1) * 0x9E3779B97F4A7C15 % (1 << 64)))
    lo = z.astype(np.uint32)  # truncation keeps the low word
    z >>= _S32
    hi = z.astype(np.uint32)
    out = []
    for w in (hi, lo):
        w >>= _S9  # 23 bits of mantissa
        w |= _ONE_BITS
        f = w.view(np.float32)  # in [1, 2)
        f -= np.float32(1)
        out.append(f)
    return out[0], out[1]
