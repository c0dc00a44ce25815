"""ANFIS (adaptive neuro-fuzzy inference system) of the paper's Section 2, equation (2).

Symbols (paper, Section 2)::

    mu_{l,j}(x_l) = 1 / (1 + ((x_l - c_{l,j}) / a_{l,j})^(2 b_{l,j}))   layer 1, bell membership
    W_k = prod_l mu_{l, j_l(k)}                                          layer 2, firing strength
    Wbar_k = W_k / sum_l W_l                                             layer 3, normalisation
    f_hat = sum_k Wbar_k (v_{k,n+1} + sum_l v_{k,l} x_l)                 layers 4-5, eq. (2)

Premise parameters (a, b, c) are fixed; the consequents ``v`` enter linearly, so
``f_hat = phi(x) . theta`` with the regressor ``phi`` returned by :meth:`Anfis.regressor`; that is
what the RLS identifier estimates.

Two rule bases are offered because the paper's "J = 2 rules for each input" reads either way:
``"grid"`` (every combination of one membership function per premise input) and ``"paired"``
(rule k uses membership function k of every input). An ANFIS with no premise input has one rule of
firing strength 1 (a constant or linear model). Consequent inputs may be scaled (``x_l * s_l``) and the
whole output multiplied by ``output_scale`` to keep the RLS well conditioned; consequents of order 0
are constants per rule.

References
----------
J.-S. R. Jang, "ANFIS: adaptive-network-based fuzzy inference system", IEEE Trans. SMC 23(3), 1993.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ControllerError, check
from .limits import check_size

__all__ = ["MembershipSet", "AnfisSpec", "Anfis", "bell"]


def bell(x: float, c: float, a: float, b: float) -> tuple[float, float]:
    """Bell membership value and its derivative in ``x``.

    ``mu = 1 / (1 + ((x - c)/a)^(2b))``; written with ``t = ((x-c)/a)^2`` so that non-integer ``b``
    and negative ``x - c`` are handled alike.
    """
    s = (x - c) / a
    t = s * s
    if t == 0.0:
        return 1.0, 0.0
    if t > 1e100:                      # far outside: mu underflows to 0 (and t**b would overflow)
        return 0.0, 0.0
    try:
        tb = t * t if b == 2.0 else t**b   # the common exponent exactly (as the kernel does)
    except OverflowError:              # a large exponent far from the centre: mu underflows to 0
        return 0.0, 0.0
    den = 1.0 + tb
    mu = 1.0 / den
    # d mu / dx = -(b t^(b-1) * 2 s / a) / den^2 = -2 b tb / (s a den^2)
    dmu = -2.0 * b * tb / (s * a * den * den)
    return mu, dmu


@dataclass(frozen=True)
class MembershipSet:
    """Bell membership functions of one premise input.

    Parameters
    ----------
    signal : int
        1-based index of the input signal (a state ``x_l`` of the structure).
    centers, widths, exponents : tuple of float
        ``c_{l,j}``, ``a_{l,j}`` (> 0), ``b_{l,j}`` (> 0), one entry per membership function.
    """

    signal: int
    centers: tuple[float, ...]
    widths: tuple[float, ...]
    exponents: tuple[float, ...]

    def __post_init__(self):
        n = len(self.centers)
        check(n >= 1, f"membership set of x{self.signal}", self.centers, "needs >= 1 function")
        check(len(self.widths) == n and len(self.exponents) == n,
              f"membership set of x{self.signal}", (self.widths, self.exponents),
              "widths and exponents must have one entry per centre")
        for j, (c, a, b) in enumerate(zip(self.centers, self.widths, self.exponents), 1):
            check(math.isfinite(c), f"c[{self.signal},{j}]", c, "must be finite")
            check(math.isfinite(a) and a > 0, f"a[{self.signal},{j}]", a, "must be > 0")
            check(math.isfinite(b) and b > 0, f"b[{self.signal},{j}]", b, "must be > 0")

    @property
    def size(self) -> int:
        return len(self.centers)


@dataclass(frozen=True)
class AnfisSpec:
    """Structure of one neuro-fuzzy approximator (fixed premises, linear consequents).

    Parameters
    ----------
    premises : tuple of MembershipSet
        One per premise input; empty for a single-rule network.
    rules : {"grid", "paired"}
    consequent_signals : tuple of int
        1-based signal indices entering the first-order consequents (ignored for ``order=0``).
    consequent_scales : tuple of float
        Multipliers of those signals inside the consequent (conditioning only).
    order : {0, 1}
        Sugeno order of the consequents.
    output_scale : float
        Multiplier of the network output (conditioning only).
    """

    premises: tuple[MembershipSet, ...] = ()
    rules: str = "grid"
    consequent_signals: tuple[int, ...] = ()
    consequent_scales: tuple[float, ...] = ()
    order: int = 1
    output_scale: float = 1.0

    def __post_init__(self):
        check(self.rules in ("grid", "paired"), "rules", self.rules, "must be 'grid' or 'paired'")
        check(self.order in (0, 1), "order", self.order, "must be 0 or 1")
        check(math.isfinite(self.output_scale) and self.output_scale != 0.0, "output_scale",
              self.output_scale, "must be finite and non-zero")
        if self.order == 1:
            check(len(self.consequent_scales) in (0, len(self.consequent_signals)),
                  "consequent_scales", self.consequent_scales,
                  "must be empty or have one entry per consequent signal")
        if self.rules == "paired" and self.premises:
            sizes = {m.size for m in self.premises}
            check(len(sizes) == 1, "rules", self.rules,
                  "'paired' needs the same number of membership functions for every input")
        # sizes before anything is built from them (a grid's rule table has prod(sizes) rows)
        check_size("network", len(self.premises), "premises")
        check_size("network", sum(m.size for m in self.premises) or 1, "memberships")
        check_size("network", self.n_rules, "rules")
        if self.order == 1:
            check_size("network", len(self.consequent_signals), "consequent_signals")

    @property
    def scales(self) -> tuple[float, ...]:
        if self.order == 0:
            return ()
        return self.consequent_scales or (1.0,) * len(self.consequent_signals)

    @property
    def n_rules(self) -> int:
        if not self.premises:
            return 1
        if self.rules == "paired":
            return self.premises[0].size
        return math.prod(m.size for m in self.premises)

    @property
    def n_consequent(self) -> int:
        """Consequent parameters per rule."""
        return 1 if self.order == 0 else len(self.consequent_signals) + 1

    @property
    def n_params(self) -> int:
        return self.n_rules * self.n_consequent

    @property
    def signals(self) -> tuple[int, ...]:
        """Every 1-based signal index the network reads."""
        sig = {m.signal for m in self.premises}
        if self.order == 1:
            sig |= set(self.consequent_signals)
        return tuple(sorted(sig))


class Anfis:
    """Evaluation of an :class:`AnfisSpec`: regressor, value and gradient.

    Signals are passed as one array ``x`` of shape ``(n,)``; the spec's 1-based indices select from it.
    """

    def __init__(self, spec: AnfisSpec):
        self.spec = spec
        self._prem_idx = np.array([m.signal - 1 for m in spec.premises], dtype=int)
        if spec.premises:
            if spec.rules == "paired":
                combos = [tuple([j] * len(spec.premises)) for j in range(spec.premises[0].size)]
            else:
                combos = list(itertools.product(*[range(m.size) for m in spec.premises]))
        else:
            combos = [()]
        self._combos = np.array(combos, dtype=int).reshape(len(combos), len(spec.premises))
        self._cons_idx = np.array([s - 1 for s in spec.consequent_signals], dtype=int) \
            if spec.order == 1 else np.zeros(0, dtype=int)
        self._cons_scale = np.array(spec.scales, dtype=float)
        self.n_rules = spec.n_rules
        self.n_params = spec.n_params

    # --- layers 1-3 ---------------------------------------------------------------------------
    def firing(self, x: np.ndarray, with_gradient: bool = False):
        """Normalised firing strengths ``Wbar`` (shape (R,)) and, optionally, ``dWbar/dx``.

        Returns
        -------
        wbar : ndarray, shape (R,)
        dwbar : ndarray, shape (R, n) or None
            Derivative with respect to every signal of ``x`` (zero columns for unused signals).
        """
        spec = self.spec
        R = self.n_rules
        if not spec.premises:
            return np.ones(1), (np.zeros((1, len(x))) if with_gradient else None)
        P = len(spec.premises)
        mu = np.empty((P, max(m.size for m in spec.premises)))
        dmu = np.empty_like(mu)
        for p, mset in enumerate(spec.premises):
            xv = float(x[mset.signal - 1])
            for j in range(mset.size):
                mu[p, j], dmu[p, j] = bell(xv, mset.centers[j], mset.widths[j], mset.exponents[j])
        rows = np.arange(P)
        mu_r = mu[rows, self._combos]          # (R, P): membership of rule r in input p
        W = np.prod(mu_r, axis=1)
        S = W.sum()
        if not S > 0.0:
            raise ControllerError(
                f"ANFIS firing strengths vanish at x={np.asarray(x)[self._prem_idx]!r}: "
                "every membership is zero (input far outside the premise range)")
        wbar = W / S
        if not with_gradient:
            return wbar, None
        dmu_r = dmu[rows, self._combos]        # (R, P)
        dwbar = np.zeros((R, len(x)))
        for p in range(P):
            others = np.prod(np.delete(mu_r, p, axis=1), axis=1) if P > 1 else np.ones(R)
            dW = dmu_r[:, p] * others
            dwbar[:, self._prem_idx[p]] += (dW - wbar * dW.sum()) / S
        return wbar, dwbar

    # --- layers 4-5 ---------------------------------------------------------------------------
    def _consequent_inputs(self, x: np.ndarray) -> np.ndarray:
        if self.spec.order == 0:
            return np.ones(1)
        return np.concatenate([x[self._cons_idx] * self._cons_scale, [1.0]])

    def regressor(self, x: np.ndarray, wbar: np.ndarray | None = None) -> np.ndarray:
        """``phi(x)`` with ``f_hat(x) = phi(x) . theta``; shape ``(n_params,)``, rule-major order."""
        if wbar is None:
            wbar, _ = self.firing(x)
        return self.spec.output_scale * np.outer(wbar, self._consequent_inputs(x)).ravel()

    def value(self, x: np.ndarray, theta: np.ndarray) -> float:
        """Network output ``f_hat(x)`` for consequents ``theta`` (shape ``(n_params,)``)."""
        return float(self.regressor(x) @ theta)

    def value_and_gradient(self, x: np.ndarray, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """``f_hat(x)`` and its analytic gradient with respect to ``x`` (shape ``(n,)``)."""
        wbar, dwbar = self.firing(x, with_gradient=True)
        v = theta.reshape(self.n_rules, self.spec.n_consequent)
        psi = v @ self._consequent_inputs(x)           # rule outputs, (R,)
        f = self.spec.output_scale * float(wbar @ psi)
        grad = dwbar.T @ psi
        if self.spec.order == 1:
            # d psi_r / d x_l = v_{r,l} s_l for the consequent signals
            dpsi = (wbar @ v[:, :-1]) * self._cons_scale
            np.add.at(grad, self._cons_idx, dpsi)
        return f, self.spec.output_scale * grad
