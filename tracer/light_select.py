"""Emissive triangles as one light set, with uniform, area and power light selection.

Sampling a light point returns the point and its pdf together (pbrt-v4 style): a triangle is
chosen with probability ``pmf[t]`` (uniform 1/T, proportional to area, or proportional to
emitted power) in O(1) by Walker's alias method (Vose's construction: "A linear algorithm for
generating random numbers with a given distribution", IEEE TSE 1991), then a point uniformly
on it, so the pdf in area measure is
``pmf[t] / area[t]`` (pbrt-v4, "Light Sampling", Sec. 12.6; uniform triangle sampling by the
square-root map, Sec. A.5.5 / Eq. A.11). Emitters are one-sided Lambertian: radiance ``Le``
leaves the front side (along the normal of ``e1 x e2``), so a triangle's power is
``pi * area * luminance(Le)``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LightSet", "luminance", "STRATEGIES"]

STRATEGIES = ("uniform", "area", "power")
REC709_Y = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 luminance weights


def alias_table(pmf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Walker/Vose alias table of a pmf (T,): (prob (T,), alias (T,) int32).

    Sample: i uniform in [0, T), keep i with probability prob[i], else take alias[i].
    """
    t = len(pmf)
    scaled = pmf * t / pmf.sum()
    prob, alias = np.ones(t), np.arange(t, dtype=np.int32)
    small = [i for i in range(t) if scaled[i] < 1.0]
    large = [i for i in range(t) if scaled[i] >= 1.0]
    while small and large:
        s, g = small.pop(), large.pop()
        prob[s], alias[s] = scaled[s], g
        scaled[g] -= 1.0 - scaled[s]
        (small if scaled[g] < 1.0 else large).append(g)
    return prob, alias  # leftovers keep prob 1 (round-off only)


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Rec. 709 luminance of (..., 3) linear RGB -> (...)."""
    return np.asarray(rgb) @ REC709_Y


class LightSet:
    """T emissive triangles.

    Args:
      tris: (T, 3, 3) vertex positions, world space.
      Le: (T, 3) emitted radiance (RGB) of each triangle's front side.
    """

    def __init__(self, tris: np.ndarray, Le: np.ndarray):
        tris = np.asarray(tris, np.float64)
        Le = np.asarray(Le, np.float64)
        if tris.ndim != 3 or tris.shape[1:] != (3, 3) or Le.shape != (tris.shape[0], 3):
            raise ValueError(f"light set wants tris (T, 3, 3) and Le (T, 3); got "
                             f"{tris.shape} and {Le.shape}")
        if tris.shape[0] == 0:
            raise ValueError("light set is empty: the scene has no emissive triangles")
        if not (np.all(np.isfinite(tris)) and np.all(np.isfinite(Le)) and np.all(Le >= 0)):
            raise ValueError("light set has non-finite vertices or negative/non-finite Le")
        self.v0 = tris[:, 0]
        self.e1 = tris[:, 1] - tris[:, 0]
        self.e2 = tris[:, 2] - tris[:, 0]
        c = np.cross(self.e1, self.e2)
        twice = np.linalg.norm(c, axis=1)
        if np.any(twice <= 0):
            raise ValueError("light set has degenerate (zero-area) triangles")
        self.area = 0.5 * twice
        self.normal = c / twice[:, None]
        self.Le = Le
        self.power = np.pi * self.area * luminance(Le)
        self._pmf = {
            "uniform": np.full(len(self), 1.0 / len(self)),
            "area": self.area / self.area.sum(),
            "power": self.power / self.power.sum(),
        }
        self._alias = {k: alias_table(v) for k, v in self._pmf.items()}
        # one row per triangle, gathered once per sample: v0, e1, e2, normal, Le
        self._rows = np.hstack([self.v0, self.e1, self.e2, self.normal, self.Le])
        # float32 component-first tables of the resampling passes (``points``, ``target``)
        self.v0c, self.e1c, self.e2c, self.normalc = (
            np.ascontiguousarray(a.T, np.float32) for a in (self.v0, self.e1, self.e2, self.normal))
        self.lum32 = luminance(Le).astype(np.float32)
        self._pdf_area = {k: v / self.area for k, v in self._pmf.items()}

    def __len__(self) -> int:
        return self.area.shape[0]

    def pmf(self, strategy: str) -> np.ndarray:
        """(T,) selection probabilities of ``strategy`` (one of STRATEGIES)."""
        if strategy not in self._pmf:
            raise ValueError(f"unknown light selection {strategy!r}; known: {', '.join(STRATEGIES)}")
        return self._pmf[strategy]

    def sample(self, strategy: str, u: np.ndarray) -> tuple[dict, np.ndarray]:
        """Sample light points.

        Args:
          strategy: light selection, one of STRATEGIES.
          u: (N, 4) uniforms in [0, 1): two for the alias table, two for the point.
        Returns:
          (y, pdf): y = dict(tri (N,) int32, x (N, 3) point, n (N, 3) normal, Le (N, 3)),
          pdf (N,) in area measure.
        """
        pmf = self.pmf(strategy)
        prob, alias = self._alias[strategy]
        i = np.minimum((u[:, 0] * len(self)).astype(np.int32), len(self) - 1)
        t = np.where(u[:, 1] < prob[i], i, alias[i])
        r = self._rows[t]
        su = np.sqrt(u[:, 2])
        b1, b2 = 1.0 - su, u[:, 3] * su
        x = r[:, 0:3] + b1[:, None] * r[:, 3:6] + b2[:, None] * r[:, 6:9]
        y = {"tri": t, "x": x, "n": r[:, 9:12], "Le": r[:, 12:15]}
        return y, pmf[t] / self.area[t]

    def points(self, strategy: str, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``sample`` reduced to what resampling needs, component-first, any trailing shape.

        Args:
          u: (4, ...) uniforms in [0, 1) (the four of ``sample``, first axis).
        Returns:
          (tri (...) int32, x (3, ...) float32 point, pdf (...) float64 area-measure pdf): the
          triangle and (up to float32 rounding) point ``sample`` picks for the same u.
        """
        self.pmf(strategy)  # the check of the name
        prob, alias = self._alias[strategy]
        i = np.minimum((u[0] * len(self)).astype(np.int32), len(self) - 1)
        a = alias.take(i)
        t = a + (u[1] < prob.take(i)) * (i - a)  # arithmetic: np.where is slow on random masks
        su = np.sqrt(u[2]).astype(np.float32)
        b2 = u[3].astype(np.float32) * su
        su -= 1
        su *= -1  # b1 = 1 - sqrt(u2)
        x = self.v0c.take(t, axis=1)
        x += su * self.e1c.take(t, axis=1)
        x += b2 * self.e2c.take(t, axis=1)
        return t, x, self._pdf_area[strategy].take(t)

    def pdf(self, strategy: str, tri: np.ndarray) -> np.ndarray:
        """(N,) area-measure pdf of ``sample`` for points on triangles ``tri`` (N,)."""
        return self.pmf(strategy)[tri] / self.area[tri]
