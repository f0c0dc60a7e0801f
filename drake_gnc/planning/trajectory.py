"""The reference the controller tracks, as one 15-row polynomial per interval (position to
snap), and the Drake source that plays it.

The Riccati generator (`riccati.MinSnapTrajectory`) gives the global trajectory; here it is
re-expanded per interval in local time, which is what Drake's `PiecewisePolynomial` plays and
what the re-planner evaluates (`PiecewiseReference.values`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numba
import numpy as np
from pydrake.polynomial import Polynomial
from pydrake.trajectories import PiecewisePolynomial

from drake_gnc.planning.riccati import MinSnapTrajectory
from drake_gnc.signals import REFERENCE

njit = functools.partial(numba.njit, cache=True)


@dataclass(frozen=True)
class PiecewiseReference:
    """The reference the controller tracks, 15 rows (position, velocity, acceleration, jerk,
    snap; m, s, map frame), as one polynomial per interval in local time:
    coeffs[k, r, m] is the coefficient of (t - breaks[k])^m in row r."""

    breaks: np.ndarray  # (K + 1,) s, increasing
    coeffs: np.ndarray  # (K, 15, n)

    @classmethod
    def from_trajectory(cls, traj: MinSnapTrajectory):
        c = traj.taylor_coefficients()  # (K, n, 3), position
        K, n, _ = c.shape
        out = np.zeros((K, REFERENCE.size, n))
        for d in range(5):
            for m in range(n - d):
                f = math.factorial(m + d) / math.factorial(m)
                out[:, 3 * d : 3 * d + 3, m] = c[:, m + d, :] * f
        return cls(np.asarray(traj.knots, float).copy(), out)

    def evaluate(self, t, rows=slice(None)):
        """The values at the times t (K,): (K, rows), by Horner's rule on each time's piece,
        held beyond the ends (vectorised: the planner's checks and the plots sample hours of
        flight)."""
        t = np.clip(np.asarray(t, float), self.breaks[0], self.breaks[-1])
        k = np.clip(np.searchsorted(self.breaks, t, side="right") - 1, 0, len(self.coeffs) - 1)
        tau = (t - self.breaks[k])[:, None]
        c = self.coeffs[:, rows, :]
        out = c[k, :, -1].copy()
        for m in range(c.shape[2] - 2, -1, -1):
            out *= tau
            out += c[k, :, m]
        return out

    def shifted(self, offset):
        """The same reference with its position rows moved by `offset` (3,): to the map frame
        and back."""
        c = self.coeffs.copy()
        c[:, REFERENCE.position, 0] += np.asarray(offset, float)
        return PiecewiseReference(self.breaks.copy(), c)

    def values(self, t):
        """The 15 values at t (signals.REFERENCE), held beyond the ends (as Drake's
        PiecewisePolynomial does)."""
        return piecewise_values(self.breaks, self.coeffs, float(t))

    def to_drake(self):
        """As Drake's PiecewisePolynomial (15x1); each row without its zero top terms."""
        n = self.coeffs.shape[2]
        # Each row's length up to its last nonzero coefficient (at least one).
        lengths = np.maximum(n - np.argmax(self.coeffs[:, :, ::-1] != 0.0, axis=2), 1)
        lengths[~np.any(self.coeffs != 0.0, axis=2)] = 1
        polys = [
            np.array([[Polynomial(c[r, :m])] for r, m in enumerate(ms)], dtype=object)
            for c, ms in zip(self.coeffs, lengths.tolist(), strict=True)
        ]
        return PiecewisePolynomial(polys, list(map(float, self.breaks)))


@njit
def polynomial_values(coeffs, tau):
    """sum_m coeffs[:, m] tau^m of each row, by Horner's rule."""
    rows, n = coeffs.shape
    out = coeffs[:, n - 1].copy()
    for m in range(n - 2, -1, -1):
        for r in range(rows):
            out[r] = out[r] * tau + coeffs[r, m]
    return out


@njit
def piecewise_values(breaks, coeffs, t):
    """The values at t of the piecewise polynomial (breaks (K + 1), coeffs (K, rows, n) in
    local time), held beyond the ends. (Compiled: the re-planner plays it every tick.)"""
    t = min(max(t, breaks[0]), breaks[-1])
    k = min(max(np.searchsorted(breaks, t, side="right") - 1, 0), len(coeffs) - 1)
    return polynomial_values(coeffs[k], t - breaks[k])
