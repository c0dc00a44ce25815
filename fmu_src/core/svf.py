"""State-variable filter: model-free derivatives of sampled signals for identification.

``F(s) = lam^n / (s + lam)^n`` in controllable canonical form. Its state ``w`` holds the filtered
signal and its first ``n - 1`` derivatives, and ``w_n' = lam^n v - sum_j a_j w_j`` gives the n-th one,
so the filtered ``y, y', ..., y^(n-1)`` and ``y^(n)`` are exact functions of the filter state; the
filter is discretised exactly for the hold of its input between samples: first-order hold (linear
interpolation) for the measured output, zero-order hold for the held control.

Identification from filtered signals replaces the paper's use of the observer's estimates and their
derivatives (Section 2, last paragraph), which is circular: the observer runs on the identified model.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from .discretize import expm
from .errors import check

__all__ = ["StateVariableFilter"]


class StateVariableFilter:
    """Exact discretisation of ``lam^n / (s + lam)^n`` for a hold of the input.

    Parameters
    ----------
    n : int
        Filter order (derivatives up to ``n`` are available).
    lam : float  [rad/s]
        Filter pole (> 0).
    T : float  [s]
        Sample period.
    hold : {"foh", "zoh"}
    """

    def __init__(self, n: int, lam: float, T: float, hold: str = "foh"):
        check(n >= 1, "svf order", n, "must be >= 1")
        check(math.isfinite(lam) and lam > 0, "svf_lambda", lam, "filter pole must be > 0")
        check(hold in ("foh", "zoh"), "hold", hold, "must be 'foh' or 'zoh'")
        self.n, self.lam, self.T, self.hold = n, lam, T, hold
        coeffs = np.poly(-lam * np.ones(n))          # s^n + a_{n-1} s^{n-1} + ... + a_0
        self.a = coeffs[1:][::-1].copy()             # a_0 .. a_{n-1}
        self.gain = lam**n
        A = np.zeros((n, n))
        A[:-1, 1:] = np.eye(n - 1)
        A[-1, :] = -self.a
        B = np.zeros(n)
        B[-1] = self.gain
        self.A, self.B = A, B

    @functools.cached_property
    def _discrete(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(Phi, G0, G1)``, computed on first use (a controller built only for its output names
        never discretises)."""
        n, T = self.n, self.T
        # Augmented exponential: state [w; v; v'] with v' constant over the sample (FOH).
        M = np.zeros((n + 2, n + 2))
        M[:n, :n] = self.A
        M[:n, n] = self.B
        M[n, n + 1] = 1.0
        E = expm(M * T)
        return E[:n, :n].copy(), E[:n, n].copy(), E[:n, n + 1].copy() / T

    @property
    def Phi(self) -> np.ndarray:
        return self._discrete[0]

    @property
    def G0(self) -> np.ndarray:
        """Multiplies v(t_k)."""
        return self._discrete[1]

    @property
    def G1(self) -> np.ndarray:
        """Multiplies v(t_{k+1}) - v(t_k)."""
        return self._discrete[2]

    def rest_state(self, v: float) -> np.ndarray:
        """Filter state at rest with a constant input ``v`` (DC gain 1)."""
        w = np.zeros(self.n)
        w[0] = v
        return w

    def advance(self, w: np.ndarray, v_prev: float, v_now: float) -> None:
        """Advance ``w`` in place over one sample; the input goes from ``v_prev`` to ``v_now``
        (linearly for FOH; ``v_prev`` held for ZOH, ``v_now`` then unused)."""
        if self.hold == "foh":
            w[:] = self.Phi @ w + self.G0 * v_prev + self.G1 * (v_now - v_prev)
        else:
            w[:] = self.Phi @ w + self.G0 * v_prev

    def derivatives(self, w: np.ndarray, v_now: float) -> np.ndarray:
        """Filtered signal and derivatives ``[v_f, v_f', ..., v_f^(n)]`` (shape (n + 1,))."""
        top = self.gain * v_now - self.a @ w
        return np.concatenate([w, [top]])
