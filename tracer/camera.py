"""A pinhole camera with Mitsuba 3's conventions (look-at frame, fov on the smaller axis).

Pixel coordinates: x to the right in [0, W), y downwards in [0, H); pixel (i, j) covers
[i, i+1) x [j, j+1), so its centre is (i + 0.5, j + 0.5).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Camera:
    """origin, target, up: world-space 3-vectors; fov: degrees across the smaller image axis."""

    origin: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 39.3077

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit (forward, right, up) vectors, float64 (3,) each."""
        f = np.subtract(self.target, self.origin).astype(np.float64)
        f /= np.linalg.norm(f)
        r = np.cross(f, self.up)
        r /= np.linalg.norm(r)
        return f, r, np.cross(r, f)

    def _scale(self, width: int, height: int) -> float:
        """World units per pixel on the image plane at distance 1."""
        return 2.0 * np.tan(np.radians(self.fov) / 2.0) / min(width, height)

    def rays(self, x: np.ndarray, y: np.ndarray, width: int, height: int):
        """Primary rays through pixel positions (x, y) (n,): (origins (n, 3), unit dirs (n, 3))."""
        f, r, u = (v.astype(np.float32) for v in self.basis())
        s = np.float32(self._scale(width, height))
        sx = (np.asarray(x, np.float32) - np.float32(0.5 * width)) * s
        sy = (np.float32(0.5 * height) - np.asarray(y, np.float32)) * s
        d = np.stack([f[i] + sx * r[i] + sy * u[i] for i in range(3)], axis=1)
        d *= (1.0 / np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2))[:, None]
        o = np.empty_like(d)
        o[:] = np.asarray(self.origin, np.float32)
        return o, d

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Camera-space z (distance along the view axis) of world points (3, n) -> (n,)."""
        f, _, _ = self.basis()
        return sum(np.float32(f[i]) * (points[i] - np.float32(self.origin[i])) for i in range(3))

    def project(self, points: np.ndarray, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (n, 2) of world points (n, 3), the inverse of ``rays``."""
        f, r, u = self.basis()
        v = points - np.asarray(self.origin)
        z = np.maximum(v @ f, 1e-9)
        s = self._scale(width, height)
        x = (v @ r) / z / s + 0.5 * width
        y = 0.5 * height - (v @ u) / z / s
        return np.stack([x, y], axis=1)

    def header(self) -> dict:
        """EXR header attributes describing this camera."""
        return {"camera_origin": list(self.origin), "camera_target": list(self.target),
                "camera_up": list(self.up), "fov": float(self.fov), "fov_axis": "smaller"}
