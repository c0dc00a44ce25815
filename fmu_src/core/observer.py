"""High-gain observer (12) of the paper, optionally extended by a lumped model-error state.

Observer (12)::

    x_hat' = F_hat(x_hat, u) + [dH_hat/dx_hat]^(-1) eps^(-1) L (y - x_hat_1)
    eps    = diag(eta, eta^2, ..., eta^m),  0 < eta <= 1

with ``F_hat_i = f_hat_i + g_hat_i x_hat_(i+1)`` (``u`` for i = m) and ``H_hat`` the map from states to
output derivatives, ``H_hat = [x_1, psi_1, ..., psi_(m-1)]`` with ``psi_j = grad(psi_(j-1)) . F_hat``
(equations (7)-(9)). Proposition 1 requires ``s^m + l_1 s^(m-1) + ... + l_m`` Hurwitz; this is checked
at construction (the paper's L = [10 10 20 20] is not, and is accepted only with ``as_printed=True``).

Extended state (not in the paper): with ``extended=True`` a state ``sigma_hat`` estimates the lumped
error of the identified model in the last output derivative (an extended high-gain observer)::

    zeta_hat_m' += sigma_hat,   sigma_hat' = l_(m+1) / eta^(m+1) (y - x_hat_1)

and ``L`` has ``m + 1`` entries, Hurwitz as a polynomial of degree ``m + 1``.

The Jacobian of ``H_hat`` is constant when ``f_i, g_i`` (i < m) are known constants (the identity in
normal-form coordinates); otherwise it is evaluated at ``x_hat`` from the analytic gradient of
``F_hat_1`` and central differences of the higher ``psi_j`` (only the paper's configuration needs it).

Between samples the observer is integrated by classical RK4 with ``substeps`` sub-steps, ``u`` held
and ``y`` interpolated linearly between the two samples.

References
----------
H. K. Khalil, "High-gain observers in nonlinear feedback control", SIAM, 2017 (extended observers).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .errors import ConfigError, ControllerError, check
from .limits import check_count
from .rk4 import rk4_step

__all__ = ["Observer", "hurwitz_roots"]


def hurwitz_roots(coeffs) -> tuple[bool, np.ndarray]:
    """Roots of ``s^n + c_1 s^(n-1) + ... + c_n`` and whether all lie in the open left half plane."""
    roots = np.roots(np.concatenate([[1.0], np.asarray(coeffs, dtype=float)]))
    return bool(np.all(roots.real < 0.0)), roots


def _fmt_roots(roots: np.ndarray) -> str:
    parts = []
    for r in sorted(roots, key=lambda z: (z.real, z.imag)):
        parts.append(f"{r.real:.4g}" if abs(r.imag) < 1e-12 else f"{r.real:.4g}{r.imag:+.4g}j")
    return "[" + ", ".join(parts) + "]"


class Observer:
    """Observer (12) for a structure of order ``m``.

    Parameters
    ----------
    m : int
    eta : float
        High-gain parameter, ``0 < eta <= 1``.
    L : sequence of float
        ``m`` gains (``m + 1`` with ``extended``).
    extended : bool
    substeps : int
        RK4 sub-steps per sample.
    jacobian : ndarray, shape (m, m), or None
        Constant Jacobian of ``H_hat`` (None: evaluated at every call from the model).
    as_printed : bool
        Accept a non-Hurwitz ``L`` (the paper's values), for reproduction only.
    """

    def __init__(self, m: int, eta: float, L, extended: bool, substeps: int,
                 jacobian: np.ndarray | None, as_printed: bool = False):
        L = np.asarray(L, dtype=float)
        n = m + 1 if extended else m
        check(math.isfinite(eta) and 0.0 < eta <= 1.0, "eta", eta, "must satisfy 0 < eta <= 1")
        check(L.shape == (n,), "L", tuple(L),
              f"needs {n} gains with extended={extended} ({'m + 1' if extended else 'm'}, m={m})")
        check(bool(np.all(np.isfinite(L))), "L", tuple(L), "must be finite")
        check_count("observer_substeps", substeps)
        ok, roots = hurwitz_roots(L)
        if not ok and not as_printed:
            raise ConfigError(
                f"L={tuple(float(v) for v in L)!r}: s^{n} + l1 s^{n-1} + ... must be Hurwitz "
                f"(Proposition 1); its roots are {_fmt_roots(roots)}")
        self.m, self.eta, self.L, self.extended, self.substeps = m, eta, L, extended, substeps
        self.roots = roots
        self.gain = L / eta ** np.arange(1, n + 1)           # eps^(-1) L (and the sigma gain)
        self.jacobian = None if jacobian is None else np.asarray(jacobian, dtype=float)
        self.jac_inv = None if jacobian is None else np.linalg.inv(self.jacobian)
        self.n = n

    # ------------------------------------------------------------------------------------------
    def jacobian_at(self, x: np.ndarray, u: float, F: Callable, grad_F1: Callable) -> np.ndarray:
        """Jacobian of ``H_hat`` at ``x``: rows ``grad psi_j``, j = 0..m-1 (see module docstring)."""
        if self.jacobian is not None:
            return self.jacobian
        m = self.m

        def psi(j, z):
            if j == 0:
                return z[0]
            if j == 1:
                return F(z, u)[0]
            return float(grad(j - 1, z) @ F(z, u))

        def grad(j, z):
            if j == 0:
                e = np.zeros(m)
                e[0] = 1.0
                return e
            if j == 1:
                return grad_F1(z)
            g = np.empty(m)
            for l in range(m):
                h = 1e-4 * max(1.0, abs(z[l]))
                zp, zm = z.copy(), z.copy()
                zp[l] += h
                zm[l] -= h
                g[l] = (psi(j, zp) - psi(j, zm)) / (2.0 * h)
            return g

        return np.array([grad(j, x) for j in range(m)])

    def rhs(self, xe: np.ndarray, y: float, u: float, F: Callable, grad_F1: Callable,
            open_loop: bool = False) -> np.ndarray:
        """Right-hand side of the (extended) observer at state ``xe`` (shape (n,)); with
        ``open_loop`` the output injection is off (no measurement)."""
        m = self.m
        x = xe[:m]
        e = 0.0 if open_loop else y - x[0]
        inj = self.gain[:m] * e
        if self.extended:
            inj = inj.copy()
            inj[m - 1] += xe[m]
        if self.jac_inv is not None:
            corr = self.jac_inv @ inj
        else:
            J = self.jacobian_at(x, u, F, grad_F1)
            try:
                corr = np.linalg.solve(J, inj)
            except np.linalg.LinAlgError:
                raise ControllerError(
                    f"observer (12): the Jacobian of H_hat is singular at x_hat={x!r} "
                    f"(det={np.linalg.det(J):.3g}); an identified g_i is zero there") from None
        dx = F(x, u) + corr
        if self.extended:
            return np.concatenate([dx, [self.gain[m] * e]])
        return dx

    def advance(self, xe: np.ndarray, y_prev: float, y_now: float, u: float, T: float,
                F: Callable, grad_F1: Callable, open_loop: bool = False) -> None:
        """Integrate ``xe`` in place over one sample of length ``T`` (RK4, ``y`` interpolated;
        ``open_loop``: on the model alone, for a missing sample)."""
        n_sub = self.substeps
        dt = T / n_sub
        dy = (y_now - y_prev) / n_sub
        for s in range(n_sub):
            y0 = y_prev + s * dy

            def rhs(c, x, y0=y0):   # y interpolated: y0 at the stage node 0, y0 + c dy after
                return self.rhs(x, y0 if c == 0.0 else y0 + c * dy, u, F, grad_F1, open_loop)
            xe[:] = rk4_step(rhs, xe, dt)
        if not np.all(np.isfinite(xe)):
            raise ControllerError(f"observer state became non-finite: {xe!r}")
