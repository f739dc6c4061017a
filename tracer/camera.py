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
        f, r, u = self.basis()
        s = self._scale(width, height)
        sx = (x - 0.5 * width) * s
        sy = (0.5 * height - y) * s
        d = f[None] + sx[:, None] * r[None] + sy[:, None] * u[None]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(np.asarray(self.origin, np.float32), d.shape)
        return np.ascontiguousarray(o, dtype=np.float32), d.astype(np.float32)

    def depth(self, points: np.ndarray) -> np.ndarray:
        """Camera-space z (distance along the view axis) of world points (n, 3) -> (n,)."""
        f, _, _ = self.basis()
        return (points - np.asarray(self.origin)) @ f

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
