"""Neuro-fuzzy identifier of the unknown ``f_i, g_i`` of class (1) (Section 2 of the paper).

For every equation ``i`` with an identified function the regression of Section 2 is::

    x_i' - f_i_known - g_i_known w_i = phi_f(x) . theta_f + (phi_g(x) w_i) . theta_g
    w_i = x_(i+1)  (i < m),   w_m = u

and ``Theta_i = [theta_f; theta_g]`` is estimated by RLS (:mod:`.rls`). Two sources of data:

``"observer"``
    the paper's choice: ``x`` and ``x'`` replaced by the observer's ``x_hat`` and ``x_hat'``.
    Circular (the observer uses the identified model) and, for output-only data, not unique
    (docs/design.md).
``"filter"``
    model-free: a state-variable filter (:mod:`.svf`) of ``y`` and ``u`` gives filtered output
    derivatives, from which the states of a known chain (``f_i, g_i`` known constants for ``i < m``)
    follow by an affine map; only equation ``m`` is identified.

Parameters of order-0 ``g`` networks are projected onto the known bounds of ``g_i``; every ``g`` value
the controller uses is clipped to them.

Abrupt plant changes (e.g. a payload step) while tracking, for filter data: :class:`ChangeDetector`
tests the normalised a-priori prediction error of the regression against its own running level.
After a change the filtered data are, for a while, a mixture of the old and the new plant: with the
new parameters the regression error is the free response of the filter ``lam^n / (s + lam)^n``
from its state at the change: a combination of its ``n`` modes (:func:`filter_transient_basis`).
Appending these modes to the regressor, with free coefficients, makes the regression exact again
from the first sample after the change (the initial-condition terms of state-variable-filter
identification; Young 1981), so the estimator can restart at once instead of waiting for the filter
transient to decay.

References
----------
P. C. Young, "Parameter estimation for continuous-time models -- a survey", Automatica 17(1),
23-39, 1981.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .anfis import Anfis
from .errors import check
from .structure import Identified, Known, PlantStructure

__all__ = ["EquationModel", "chain_map", "ChangeDetector", "filter_transient_basis"]


class EquationModel:
    """Identified model of equation ``i``: ``x_i' = f_hat_i(x) + g_hat_i(x) w_i``.

    Parameter vector layout: ``[theta_f (if f_i identified), theta_g (if g_i identified)]``.
    """

    def __init__(self, i: int, f, g):
        self.i = i
        self.f, self.g = f, g
        self.f_net = Anfis(f.anfis) if isinstance(f, Identified) else None
        self.g_net = Anfis(g.anfis) if isinstance(g, Identified) else None
        self.nf = self.f_net.n_params if self.f_net else 0
        self.ng = self.g_net.n_params if self.g_net else 0
        self.n_params = self.nf + self.ng
        self.theta0 = np.zeros(self.n_params)
        self.lower = np.full(self.n_params, -np.inf)
        self.upper = np.full(self.n_params, np.inf)
        for fn, net, off in ((f, self.f_net, 0), (g, self.g_net, self.nf)):
            if net is None:
                continue
            nc = net.spec.n_consequent
            const = off + np.arange(net.n_rules) * nc + (nc - 1)   # rule constants
            self.theta0[const] = fn.prior / net.spec.output_scale
            if net.spec.order == 0:
                lo, hi = sorted((fn.lower / net.spec.output_scale, fn.upper / net.spec.output_scale))
                self.lower[off:off + net.n_params] = lo
                self.upper[off:off + net.n_params] = hi
        self.has_bounds = bool(np.isfinite(self.lower).any() or np.isfinite(self.upper).any())

    def rule_constants(self, include_g: bool = False) -> np.ndarray:
        """Indices of the rule-constant consequents (``v_(k, n+1)`` of (2)) of the f network
        (and of the g network with ``include_g``)."""
        out = []
        nets = ((self.f_net, 0), (self.g_net, self.nf)) if include_g else ((self.f_net, 0),)
        for net, off in nets:
            if net is not None:
                nc = net.spec.n_consequent
                out.append(off + np.arange(net.n_rules) * nc + (nc - 1))
        return np.concatenate(out) if out else np.zeros(0, dtype=int)

    def extrapolate_rules(self, theta: np.ndarray, P: np.ndarray, P0: float) -> None:
        """Fill in what the data did not inform, from the neighbouring rules (in place).

        For an f network with one premise input (rules along a line), each consequent's remaining
        prior share ``rho = P_ii / P0`` (1: nothing learned, 0: fully determined by the data) says
        how much of it the identification left at the prior. Going outward from the best-informed
        rule, each rule's consequents are pulled towards those of its inner neighbour by ``rho``:
        a rule over a region the commissioning did not reach gets its neighbour's local linear
        model (constant extrapolation) instead of the prior's zeros. Other structures: unchanged.
        """
        net = self.f_net
        if net is None or len(net.spec.premises) != 1 or net.n_rules < 2:
            return
        R, nc = net.n_rules, net.spec.n_consequent
        order = np.argsort(net.spec.premises[0].centers, kind="stable")
        rho = np.clip(np.diag(P)[:self.nf] / P0, 0.0, 1.0).reshape(R, nc)
        th = theta[:self.nf].reshape(R, nc)
        best = int(np.argmin(rho.mean(axis=1)[order]))
        for pos in list(range(best + 1, R)) + list(range(best - 1, -1, -1)):
            r, nb = order[pos], order[pos - 1 if pos > best else pos + 1]
            th[r] += rho[r] * (th[nb] - th[r])

    def f_value(self, x: np.ndarray, theta: np.ndarray) -> float:
        if self.f_net is None:
            return self.f.value
        return self.f_net.value(x, theta[:self.nf])

    def g_value(self, x: np.ndarray, theta: np.ndarray) -> float:
        """``g_hat_i(x)`` clipped to its known bounds."""
        if self.g_net is None:
            return self.g.value
        v = self.g_net.value(x, theta[self.nf:])
        return min(max(v, self.g.lower), self.g.upper)

    def f_grad(self, x: np.ndarray, theta: np.ndarray) -> tuple[float, np.ndarray]:
        if self.f_net is None:
            return self.f.value, np.zeros(len(x))
        return self.f_net.value_and_gradient(x, theta[:self.nf])

    def g_grad(self, x: np.ndarray, theta: np.ndarray) -> tuple[float, np.ndarray]:
        if self.g_net is None:
            return self.g.value, np.zeros(len(x))
        return self.g_net.value_and_gradient(x, theta[self.nf:])

    def regression(self, x: np.ndarray, w: float, xdot: float) -> tuple[np.ndarray, float]:
        """Regressor and target of the linear-in-parameters form of equation ``i``."""
        target = xdot
        parts = []
        if self.f_net is None:
            target -= self.f.value
        else:
            parts.append(self.f_net.regressor(x))
        if self.g_net is None:
            target -= self.g.value * w
        else:
            parts.append(self.g_net.regressor(x) * w)
        return np.concatenate(parts), target


def equation_models(structure: PlantStructure) -> list[EquationModel]:
    """One :class:`EquationModel` per equation with an identified function."""
    models = []
    for i in range(1, structure.m + 1):
        f, g = structure.f[i - 1], structure.g[i - 1]
        if isinstance(f, Identified) or isinstance(g, Identified):
            models.append(EquationModel(i, f, g))
    return models


def chain_map(structure: PlantStructure) -> np.ndarray:
    """Affine map from output derivatives to the states of a known chain.

    Returns ``C`` of shape ``(m + 1, m + 2)`` with
    ``[x_1, ..., x_m, x_m'] = C @ [y, y', ..., y^(m), 1]``, valid when every ``f_i, g_i`` (i < m)
    is a known constant: ``x_1 = y`` and ``x_(i+1) = (x_i' - f_i) / g_i``.
    """
    check(structure.is_known_chain(), "identification data", "filter",
          "needs known constant f_i, g_i for i < m (a known chain); use 'observer' otherwise")
    m = structure.m
    C = np.zeros((m + 1, m + 2))
    C[0, 0] = 1.0

    def deriv(row: np.ndarray) -> np.ndarray:
        d = np.zeros_like(row)
        d[1:m + 1] = row[0:m]          # shift y^(k) -> y^(k+1); the constant drops
        return d

    for i in range(1, m):
        f, g = structure.f[i - 1].value, structure.g[i - 1].value
        row = deriv(C[i - 1])
        row[-1] -= f
        C[i] = row / g
    C[m] = deriv(C[m - 1])
    return C


def filter_transient_basis(lam: float, n: int, tau: float) -> np.ndarray:
    """Free-response modes of ``lam^n / (s + lam)^n`` at ``tau`` seconds after an origin.

    Returns ``[(lam tau)^j exp(-lam tau) / j!  for j = 0 .. n-1]`` (shape (n,), each at most 1).
    The span of these functions does not depend on the origin, so any free response of the filter
    that started before the origin is a fixed combination of them afterwards.
    """
    x = lam * tau
    out = np.empty(n)
    out[0] = math.exp(-x)
    for j in range(1, n):
        out[j] = out[j - 1] * x / j
    return out


class ChangeDetector:
    """Residual test for abrupt changes of the identified plant.

    The normalised a-priori prediction error ``e = (Y - phi . theta) / sqrt(1 + phi . phi)`` is
    compared with its running level ``s`` (an exponentially weighted mean square)::

        change  if  |e| > threshold sqrt(s) + floor
        s <- (1 - a) s + a min(e^2, (threshold sqrt(s) + floor)^2),   a = T / window

    The update of ``s`` is capped at the test bound so that a change does not raise the level it is
    tested against. The level lives in the controller state; this object holds the constants.

    Parameters
    ----------
    threshold : float
        Multiple of the running RMS error that signals a change (> 0).
    floor : float
        Absolute part of the bound (> 0): an exactly fitting model does not signal every sample.
    window : float  [s]
        Time constant of the running level.
    T : float  [s]
        Sample period.
    """

    def __init__(self, threshold: float, floor: float, window: float, T: float):
        self.threshold, self.floor = threshold, floor
        self.a = min(1.0, T / window)

    def test(self, e: float, level: float) -> tuple[bool, float]:
        """``(change, new level)`` for the normalised error ``e``; ``level`` NaN: first sample."""
        if not math.isfinite(level):
            level = e * e
        bound = self.threshold * math.sqrt(level) + self.floor
        new_level = (1.0 - self.a) * level + self.a * min(e * e, bound * bound)
        return abs(e) > bound, new_level
