"""A pinhole camera with Mitsuba 3's conventions (look-at frame, fov on the smaller axis).

Pixel coordinates: x to the right in [0, W), y downwards in [0, H); pixel (i, j) covers
[i, i+1) x [j, j+1), so its centre is (i + 0.5, j + 0.5).

Sub-pixel jitter for temporal anti-aliasing: a camera with ``jitter = (jx, jy)`` (pixels) sees
at pixel position (x, y) what the un-jittered camera sees at (x + jx, y + jy), so pixel (i, j)
of a jittered frame is the box [i + jx, i + 1 + jx) x [j + jy, j + 1 + jy) of the un-jittered
image, and image content moves by -jitter. ``halton_jitter`` is the sequence of frames.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def radical_inverse(i: int, base: int) -> float:
    """The base-``base`` radical inverse of i >= 0 in [0, 1): Halton's sequence (Halton 1960;
    Pharr et al., PBR 4th ed., sec. 8.6.1, eq. 8.19)."""
    inv, f, r = 1.0 / base, 1.0 / base, 0.0
    while i > 0:
        i, digit = divmod(i, base)
        r += digit * f
        f *= inv
    return r


def halton_jitter(frame: int) -> tuple[float, float]:
    """Sub-pixel jitter (jx, jy) in [-0.5, 0.5)^2 pixels of frame ``frame`` >= 0: the Halton
    (2, 3) point of index frame + 1, centred on 0 (index 0 is the corner (0, 0), so it is
    skipped, as in Karis, "High-quality temporal supersampling", SIGGRAPH 2014 courses)."""
    return radical_inverse(frame + 1, 2) - 0.5, radical_inverse(frame + 1, 3) - 0.5


@dataclasses.dataclass(frozen=True)
class Camera:
    """origin, target, up: world-space 3-vectors; fov: degrees across the smaller image axis;
    jitter: sub-pixel offset (jx, jy) of every sampling position, pixels (module docstring)."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 39.3077
    jitter: tuple[float, float] = (0.0, 0.0)

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (forward, right, up) vectors, float64 (3,) each (read-only; computed once,
        since every batch of every render asks for them)."""
        cached = self.__dict__.get("_basis")
        if cached is None:
            f = np.subtract(self.target, self.origin).astype(np.float64)
            f /= np.linalg.norm(f)
            r = np.cross(f, self.up)
            r /= np.linalg.norm(r)
            cached = (f, r, np.cross(r, f))
            for v in cached:
                v.setflags(write=False)
            object.__setattr__(self, "_basis", cached)
        return cached

    def _basis32(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``basis()`` in float32 (cached too: a batch's rays are float32)."""
        cached = self.__dict__.get("_basis32_")
        if cached is None:
            cached = tuple(v.astype(np.float32) for v in self.basis())
            object.__setattr__(self, "_basis32_", cached)
        return cached

    def _scale(self, width: int, height: int) -> float:
        """World units per pixel on the image plane at distance 1."""
        return 2.0 * np.tan(np.radians(self.fov) / 2.0) / min(width, height)

    def directions(self, x: np.ndarray, y: np.ndarray, width: int, height: int) -> np.ndarray:
        """Unit directions (3, n) float32 of the primary rays through pixel positions (x, y) (n,)
        (component-first, the integrator's layout; the rays start at ``origin``)."""
        f, r, u = self._basis32()
        s = np.float32(self._scale(width, height))
        x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
        if self.jitter != (0.0, 0.0):  # skipped when off: un-jittered renders stay bit-identical
            x, y = x + np.float32(self.jitter[0]), y + np.float32(self.jitter[1])
        sx = (x - np.float32(0.5 * width)) * s
        sy = (np.float32(0.5 * height) - y) * s
        d = np.empty((3, len(sx)), np.float32)
        for i in range(3):
            np.multiply(sx, r[i], out=d[i])
            d[i] += sy * u[i]
            d[i] += f[i]
        d *= 1.0 / np.sqrt(np.einsum("ij,ij->j", d, d))  # one call for the squared lengths
        return d

    def rays(self, x: np.ndarray, y: np.ndarray, width: int, height: int):
        """Primary rays through pixel positions (x, y) (n,): (origins (n, 3), unit dirs (n, 3))."""
        d = self.directions(x, y, width, height)
        o = np.empty((d.shape[1], 3), np.float32)
        o[:] = np.asarray(self.origin, np.float32)
        return o, np.stack((d[0], d[1], d[2]), axis=1)

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Camera-space z (distance along the view axis) of world points (3, n) -> (n,)."""
        f = self._basis32()[0].astype(points.dtype)
        v = points - np.asarray(self.origin, points.dtype)[:, None]
        return np.einsum("ij,i->j", v, f)  # one call instead of five products and sums

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (n, 2) of world points (n, 3), the inverse of ``rays`` (jitter
        included: an un-jittered camera gives the un-jittered position)."""
        f, r, u = self.basis()
        v = points - np.asarray(self.origin)
        z = np.maximum(v @ f, 1e-9)
        s = self._scale(width, height)
        x = (v @ r) / z / s + 0.5 * width - self.jitter[0]
        y = 0.5 * height - (v @ u) / z / s - self.jitter[1]
        return np.stack([x, y], axis=1)

    def header(self) -> dict:
        """EXR header attributes describing this camera."""
        return {"camera_origin": list(self.origin), "camera_target": list(self.target),
                "camera_up": list(self.up), "fov": float(self.fov), "fov_axis": "smaller",
                "jitter_x": float(self.jitter[0]), "jitter_y": float(self.jitter[1])}

    def jittered(self, frame: int) -> "Camera":
        """This camera with the sub-pixel jitter of frame ``frame`` (``halton_jitter``)."""
        return dataclasses.replace(self, jitter=halton_jitter(frame))
