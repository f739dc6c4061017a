"""Weighted reservoirs over all pixels at once (numpy, struct of arrays).

A reservoir (Bitterli et al. 2020, "Spatiotemporal reservoir resampling for real-time ray
tracing with dynamic direct lighting", Alg. 1-3) holds one kept sample ``y``, the running sum
of the resampling weights ``w_sum``, the number of candidates seen ``M``, the target value of
the kept sample ``p_hat`` (at the reservoir's owner) and the unbiased contribution weight
``W = w_sum / (M p_hat(y))`` (Eq. 6). ``Reservoirs`` stores N of them as arrays whose *last*
axis is N (sample fields may be (N,) or component-first (C, N)), so one resampling step
updates every pixel with a few contiguous numpy operations.

No random numbers are drawn here: every step takes its uniforms ``u`` from the caller, whose
RNG is keyed by (seed, frame, pass), so results are reproducible and nothing hides state.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Reservoirs"]


def _check_weights(w: np.ndarray) -> None:
    if not np.all(np.isfinite(w) & (w >= 0)):
        raise ValueError("reservoir weight must be finite and >= 0 (got NaN, Inf or < 0)")


@dataclasses.dataclass
class Reservoirs:
    """N weighted reservoirs.

    Attributes:
      sample: dict name -> (..., N) array; the kept sample ``y`` (any fields, e.g. a light
        index (N,) and a point on it (3, N)).
      w_sum: (N,) float64 sum of resampling weights seen.
      M: (N,) float64 number of candidates represented (merges add the other's M).
      p_hat: (N,) float64 target function of the kept sample, evaluated at the owner.
      W: (N,) float64 contribution weight (valid after ``finalize``; 0 for empty reservoirs).
    """

    sample: dict
    w_sum: np.ndarray
    M: np.ndarray
    p_hat: np.ndarray
    W: np.ndarray

    @classmethod
    def empty(cls, n: int, like: dict) -> "Reservoirs":
        """N empty reservoirs whose sample fields have the leading shapes/dtypes of ``like``.

        ``like``: dict name -> array (..., any length >= 0); only the shape before the last
        axis and the dtype are used.
        """
        sample = {k: np.zeros(np.shape(v)[:-1] + (n,), np.asarray(v).dtype)
                  for k, v in like.items()}
        z = lambda: np.zeros(n, np.float64)  # noqa: E731
        return cls(sample, z(), z(), z(), z())

    @classmethod
    def resample(cls, sample: dict, w: np.ndarray, p_hat: np.ndarray, m: np.ndarray,
                 u: np.ndarray) -> "Reservoirs":
        """One reservoir per point from K weighted inputs at once (RIS, Talbot et al. 2005).

        Point i keeps input j with probability w[j, i] / sum_j w[j, i]: the distribution of
        streaming the K inputs through ``update``/``merge`` one by one (Bitterli et al. 2020,
        Alg. 2 and 4), in one vectorised pass with one uniform per point (the inverse CDF of
        the running sums). Call ``finalize`` afterwards.

        Args:
          sample: dict name -> (..., K, N) the inputs' fields.
          w: (K, N) resampling weights >= 0 (0: an invalid or rejected input).
          p_hat: (K, N) the owner's target at each input.
          m: (N,) candidates the result represents (K fresh ones, or the inputs' summed M).
          u: (N,) uniforms in [0, 1).
        """
        w = np.asarray(w, np.float64)
        _check_weights(w)
        k, n = w.shape
        c = np.empty_like(w)  # the running sums (np.cumsum's, row by row: faster on axis 0)
        c[0] = w[0]
        for i in range(1, k):
            np.add(c[i - 1], w[i], out=c[i])
        w_sum = c[-1].copy()
        # the first j with c[j] > u w_sum: an input of weight 0 is never kept
        j = np.minimum(np.count_nonzero(c <= u * w_sum, axis=0), k - 1)
        flat = j * n + np.arange(n)  # index into the (K * N) flattened input axis
        picked = {name: v.reshape(v.shape[:-2] + (k * n,)).take(flat, axis=-1)
                  for name, v in sample.items()}
        ph = np.asarray(p_hat, np.float64).reshape(-1).take(flat) * (w_sum > 0)
        z = np.zeros(n, np.float64)
        return cls(picked, w_sum, np.asarray(m, np.float64) + z, ph, z.copy())

    def __len__(self) -> int:
        return self.w_sum.shape[0]

    def copy(self) -> "Reservoirs":
        return Reservoirs({k: v.copy() for k, v in self.sample.items()}, self.w_sum.copy(),
                          self.M.copy(), self.p_hat.copy(), self.W.copy())

    def take(self, idx: np.ndarray) -> "Reservoirs":
        """Reservoirs gathered at integer indices ``idx`` (K,) -> K reservoirs (copies)."""
        return Reservoirs({k: v.take(idx, axis=-1) for k, v in self.sample.items()},
                          self.w_sum[idx], self.M[idx], self.p_hat[idx], self.W[idx])

    def _keep(self, sample: dict, p_hat: np.ndarray, w: np.ndarray, u: np.ndarray) -> None:
        """Add weight ``w`` and replace the kept sample with probability w / w_sum (new)."""
        _check_weights(w)
        self.w_sum += w
        # u < w / w_sum without the division: false for w = 0, true for the first w > 0.
        take = u * self.w_sum < w
        for k, v in self.sample.items():
            np.copyto(v, sample[k], where=take)
        np.copyto(self.p_hat, p_hat, where=take)

    def update(self, sample: dict, w: np.ndarray, p_hat: np.ndarray, u: np.ndarray,
               m: float | np.ndarray = 1.0) -> None:
        """Stream one candidate into every reservoir (Bitterli et al. 2020, Alg. 2, ``update``).

        Args:
          sample: dict name -> (..., N) candidate fields.
          w: (N,) resampling weight p_hat(x) / p(x) >= 0 (0 for an invalid candidate).
          p_hat: (N,) target value of the candidate at the owner.
          u: (N,) uniforms in [0, 1).
          m: candidates this update counts for (1 for a fresh candidate).
        """
        self._keep(sample, np.asarray(p_hat, np.float64), np.asarray(w, np.float64), u)
        self.M += m

    def merge(self, other: "Reservoirs", p_hat_here: np.ndarray, u: np.ndarray,
              mask: np.ndarray | None = None) -> np.ndarray:
        """Combine ``other``'s reservoirs into these (Bitterli et al. 2020, Alg. 4 / Eq. 7).

        The other's sample enters with weight p_hat_here(y_other) * W_other * M_other, where
        ``p_hat_here`` is the target of *this* owner evaluated at the other's sample. When both
        share one target (the lecture's ``merge``) this weight equals the other's ``w_sum``,
        so merging is the same as one stream over both inputs. Call ``finalize`` afterwards.

        Args:
          other: N reservoirs (finalized: their W is set).
          p_hat_here: (N,) this owner's target at the other's sample.
          u: (N,) uniforms in [0, 1).
          mask: (N,) bool, False where the other is rejected (contributes neither weight nor M).
        Returns:
          (N,) the weight each other entered with (0 where masked).
        """
        p_hat_here = np.asarray(p_hat_here, np.float64)
        w = p_hat_here * other.W * other.M
        m = other.M
        if mask is not None:
            w = np.where(mask, w, 0.0)
            m = np.where(mask, m, 0.0)
        self._keep(other.sample, p_hat_here, w, u)
        self.M += m
        return w

    def finalize(self, z: np.ndarray | None = None) -> None:
        """Set W = w_sum / (Z p_hat(y)) with Z = M (Eq. 6) or a given normaliser.

        ``z`` (N,) is the unbiased 1/Z normalisation of Bitterli et al. 2020, Alg. 6: the
        summed M of only those inputs whose target (with visibility) is positive at y.
        W is 0 wherever p_hat(y) = 0 or Z = 0 (no sample, or no input could produce it).
        """
        z = self.M if z is None else np.asarray(z, np.float64)
        den = z * self.p_hat
        ok = den > 0
        self.W = np.where(ok, self.w_sum / np.where(ok, den, 1.0), 0.0)
