"""Reference generator of Section 5: a square wave through ``gain / (s + p)^n``.

The paper: amplitude 10, zero mean, 20 s period, filter ``1/(s+2)^3`` (DC gain 1/8, so ``y_d`` swings
between +-1.25 rad). Choices the paper leaves open, fixed here: the filter starts at rest at tracking
time 0 and the wave is high (+amplitude) for the first half period.

``y_d`` and its derivatives come from the filter's state (controllable canonical form): the state is
``[y_d, y_d', ..., y_d^(n-1)]``, ``y_d^(n) = gain r - sum a_j y_d^(j)``, and higher derivatives follow
from ``r' = 0`` between the wave's jumps. The input ``r`` is constant over a sample when the jumps fall on
sample instants (10 s is a multiple of 0.01 s), so the zero-order-hold discretisation is exact.

An external reference (``source="external"``) is smoothed by the same filter with unit DC gain so that
its derivatives exist.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from .discretize import expm
from .errors import check
from .limits import check_count

__all__ = ["Reference"]


class Reference:
    """Discrete reference filter.

    Parameters
    ----------
    order : int
        Filter order ``n`` (the paper: 3).
    pole : float  [rad/s]
        ``p`` in ``gain / (s + p)^n`` (the paper: 2).
    gain : float
        Numerator (the paper: 1; ``p^n`` for unit DC gain).
    amplitude, period : float
        Square wave (the paper: 10 and 20 s).
    T : float  [s]
        Sample period.
    n_derivatives : int
        How many derivatives of ``y_d`` are returned (the controller needs ``m``).
    """

    def __init__(self, order: int, pole: float, gain: float, amplitude: float, period: float,
                 T: float, n_derivatives: int):
        check_count("ref_order", order)
        check(math.isfinite(pole) and pole > 0, "ref_pole", pole, "must be > 0")
        check(math.isfinite(gain) and gain != 0, "ref_gain", gain, "must be finite and non-zero")
        check(math.isfinite(amplitude), "ref_amplitude", amplitude, "must be finite")
        check(math.isfinite(period) and period > 0, "ref_period", period, "must be > 0")
        self.order, self.pole, self.gain = order, pole, gain
        self.amplitude, self.period, self.T = amplitude, period, T
        self.n_derivatives = n_derivatives
        coeffs = np.poly(-pole * np.ones(order))
        self.a = coeffs[1:][::-1].copy()           # a_0..a_{n-1}
        A = np.zeros((order, order))
        A[:-1, 1:] = np.eye(order - 1)
        A[-1] = -self.a
        B = np.zeros(order)
        B[-1] = gain
        self._B = B
        self._a = [float(v) for v in self.a]
        self.A = A
        half = period / 2.0 / T
        self.half_period_steps = int(round(half)) if abs(half - round(half)) < 1e-9 else None

    def square(self, k: int) -> float:
        """Square wave at tracking sample ``k >= 0``: high for the first half period."""
        if self.half_period_steps is not None:
            phase = (k // self.half_period_steps) % 2
        else:
            phase = int(math.floor(k * self.T / (self.period / 2.0) + 1e-9)) % 2
        return self.amplitude if phase == 0 else -self.amplitude

    @functools.cached_property
    def _discrete(self) -> tuple:
        """``(Phi, Gam)`` of the filter with ``r`` held over a sample, and their rows as floats;
        computed on first use (a controller built only for its output names never discretises)."""
        order = self.order
        M = np.zeros((order + 1, order + 1))
        M[:order, :order] = self.A
        M[:order, order] = self._B
        E = expm(M * self.T)
        Phi, Gam = E[:order, :order].copy(), E[:order, order].copy()
        return Phi, Gam, [[float(v) for v in row] for row in Phi], [float(v) for v in Gam]

    @property
    def Phi(self) -> np.ndarray:
        return self._discrete[0]

    @property
    def Gam(self) -> np.ndarray:
        return self._discrete[1]


    # The sums below run left to right on floats, as in the compiled kernel (_kernel.c), so that
    # every controller tracks bit for bit the same y_d (BLAS kernels may order or fuse them).
    def derivatives(self, w: np.ndarray, r: float) -> np.ndarray:
        """``[y_d, y_d', ..., y_d^(n_derivatives)]`` from the filter state ``w`` and input ``r``."""
        n, a = self.order, self._a
        # state derivatives of the companion form: w_j' = w_{j+1}, w_n' = gain r - a.w
        jet = [float(v) for v in w]
        jet.append(self.gain * r - _dot(a, jet))
        # beyond the filter order: differentiate y_d^(n) = gain r - a . w with r' = 0
        while len(jet) < self.n_derivatives + 1:
            jet.append(-_dot(a, jet[-n:]))
        return np.array(jet[:self.n_derivatives + 1])

    def advance(self, w: np.ndarray, r: float) -> None:
        """Advance the filter state in place over one sample with ``r`` held."""
        x = [float(v) for v in w]
        w[:] = [_dot(row, x) + g * r for row, g in zip(self._discrete[2], self._discrete[3])]


def _dot(a, b) -> float:
    """``sum(a_i b_i)`` left to right from 0.0."""
    s = 0.0
    for x, y in zip(a, b):
        s += x * y
    return s
