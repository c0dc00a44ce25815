"""Backstepping controller (13)-(15) of the paper with smooth variable-structure terms.

Errors and virtual controls (Section 4)::

    z_1 = x_hat_1 - x_1d,            z_i = x_hat_i - x_id
    x_(i+1)d = -g_hat_i^(-1) (g_(i-1)U z_(i-1) + c_i z_i + f_hat_i - x_id' + u_(i+1)d,vsc)
    u        = -g_hat_m^(-1) (g_(m-1)U z_(m-1) + c_m z_m + f_hat_m - x_md' + u_(m+1)d,vsc)      (15)

Smooth VSC (13) and adaptive bound (14)::

    u_vsc,i   = K_hat_i . phi_bar_i,   phi_bar_i = (2/pi) arctan(z_i / mu_i) w_i
    K_hat_i'  = Gamma_i (phi_bar_i z_i - sigma_i K_hat_i)

with the paper's weight vector ``w_i = [1, ||x_(i+1)d||, g_iU, 1]``. Its second entry depends on the
VSC output itself (the law is implicit); ``vsc_weights="as_printed"`` uses the previous sample's
``|x_(i+1)d|`` (the nearest explicit reading), the default uses a constant vector.

Two ways to get the derivatives ``x_id'`` of the virtual controls:

``"analytic"``
    exact, when every ``f_i, g_i`` (i < m) is a known constant (e.g. normal-form coordinates) and VSC
    acts at the last step only: every virtual control is then affine in ``x_hat`` and ``y_d, y_d', ...``
    and its time derivative along the known equations ``x_hat_i' = f_i + g_i x_hat_(i+1)`` is affine
    too; the forms are precomputed from the gains.
``"difference"`` / ``"command_filter"``
    numerical, for any structure: the backward difference of successive samples (what a discrete
    implementation of the paper does), or a second-order command filter (natural frequency ``omega``,
    damping ``zeta``) that returns a smooth derivative.

The known coupling gain ``g_(i-1)`` replaces ``g_(i-1)U`` when ``g_(i-1)`` is known. Division by
``g_hat`` is bounded away from zero (``|g_hat| >= g_min``) unless ``g_min = 0`` (as printed).
The identified model error ``sigma_hat`` of the extended observer is compensated in the last step.

References
----------
M. Krstic, I. Kanellakopoulos, P. Kokotovic, "Nonlinear and Adaptive Control Design", Wiley, 1995.
J. A. Farrell, M. Polycarpou, M. Sharma, W. Dong, "Command filtered backstepping", IEEE TAC, 2009.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .discretize import expm
from .errors import check
from .limits import check_size
from .structure import Known

__all__ = ["BacksteppingGains", "Backstepping"]

TWO_OVER_PI = 2.0 / math.pi


@dataclass(frozen=True)
class BacksteppingGains:
    """Design parameters of (13)-(15); tuples have one entry per step ``i = 1..m``."""

    c: tuple[float, ...]
    mu: tuple[float, ...]
    Gamma: tuple[float, ...]
    sigma: tuple[float, ...]
    g_U: tuple[float, ...]
    vsc_steps: tuple[int, ...]
    vsc_weights: str | tuple[float, ...]
    K0: float
    K_min: float
    K_max: float
    g_min: float
    derivative: str
    cf_omega: float
    cf_zeta: float

    def validate(self, m: int) -> None:
        for name in ("c", "mu", "Gamma", "sigma", "g_U"):
            vals = getattr(self, name)
            check(len(vals) == m, name, vals, f"needs one value per step (m={m})")
            for i, v in enumerate(vals, 1):
                rule_ok = math.isfinite(v) and (v > 0 if name in ("c", "mu", "Gamma", "g_U") else v >= 0)
                check(rule_ok, f"{name}[{i}]", v, "must be > 0" if name != "sigma" else "must be >= 0")
        for s in self.vsc_steps:
            check(1 <= s <= m, "vsc_steps", self.vsc_steps, f"steps must lie in 1..{m}")
        if isinstance(self.vsc_weights, str):
            check(self.vsc_weights == "as_printed", "vsc_weights", self.vsc_weights,
                  "must be 'as_printed' or a tuple of non-negative weights")
        else:
            check_size("vsc_weights", len(self.vsc_weights), "vsc_weights")
            check(all(math.isfinite(w) and w >= 0 for w in self.vsc_weights),
                  "vsc_weights", self.vsc_weights, "must be non-negative and finite")
        check(math.isfinite(self.K0), "K0", self.K0, "must be finite")
        check(self.K_min <= self.K0 <= self.K_max, "K0", self.K0,
              f"must lie within [K_min, K_max] = [{self.K_min}, {self.K_max}]")
        check(self.g_min >= 0 and math.isfinite(self.g_min), "g_min", self.g_min, "must be >= 0")
        check(self.derivative in ("analytic", "difference", "command_filter"), "derivative",
              self.derivative, "must be 'analytic', 'difference' or 'command_filter'")
        check(math.isfinite(self.cf_omega) and self.cf_omega > 0, "cf_omega", self.cf_omega, "must be > 0")
        check(math.isfinite(self.cf_zeta) and self.cf_zeta > 0, "cf_zeta", self.cf_zeta, "must be > 0")

    @property
    def n_weights(self) -> int:
        return 4 if isinstance(self.vsc_weights, str) else len(self.vsc_weights)


class Backstepping:
    """Evaluates (13)-(15) for a structure; holds only derived constants (no evolving state).

    The evolving quantities (``K_hat``, the previous virtual controls, the command-filter states)
    live in the controller state and are passed in.
    """

    def __init__(self, structure, gains: BacksteppingGains, T: float, models: dict):
        m = structure.m
        gains.validate(m)
        self.m, self.gains, self.T, self.structure = m, gains, T, structure
        self.models = models            # {i: EquationModel} for the identified equations
        self.analytic = gains.derivative == "analytic"
        if self.analytic:
            check(structure.is_known_chain(), "derivative", "analytic",
                  "needs known constant f_i, g_i for i < m; use 'command_filter' otherwise")
            check(tuple(gains.vsc_steps) in ((), (m,)), "vsc_steps", gains.vsc_steps,
                  f"with analytic derivatives VSC acts at the last step only (step {m})")
            self._forms()
        self.vsc_mask = np.zeros(m, dtype=bool)
        for s in gains.vsc_steps:
            self.vsc_mask[s - 1] = True
        self.const_w = None if isinstance(gains.vsc_weights, str) else np.array(gains.vsc_weights, float)

    @functools.cached_property
    def _command_filter(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Gam)`` of the command filter over one sample (computed on first use)."""
        om, ze = self.gains.cf_omega, self.gains.cf_zeta
        M = np.zeros((3, 3))
        M[:2, :2] = [[0.0, 1.0], [-om * om, -2 * ze * om]]
        M[1, 2] = om * om
        E = expm(M * self.T)
        return E[:2, :2].copy(), E[:2, 2].copy()

    # ---- analytic path -------------------------------------------------------------------------
    def _forms(self) -> None:
        """Affine forms over ``v = [x_hat_1..x_hat_m, y_d, y_d', .., y_d^(m), 1]``."""
        m, s, c = self.m, self.structure, self.gains.c
        nv = 2 * m + 2
        X = lambda i: i - 1          # noqa: E731 - index of x_hat_i
        YD = lambda j: m + j         # noqa: E731 - index of y_d^(j)
        ONE = 2 * m + 1
        f = [s.f[i].value for i in range(m - 1)]
        g = [s.g[i].value for i in range(m - 1)]

        def D(a):
            d = np.zeros(nv)
            assert a[X(m)] == 0.0 and a[YD(m)] == 0.0
            for i in range(1, m):
                d[X(i + 1)] += a[X(i)] * g[i - 1]
                d[ONE] += a[X(i)] * f[i - 1]
            for j in range(m):
                d[YD(j + 1)] += a[YD(j)]
            return d

        e = np.eye(nv)
        xd = [None, e[YD(0)]]                     # xd[i] = x_id
        z = [np.zeros(nv)]                        # z[0] = 0
        for i in range(1, m):
            z.append(e[X(i)] - xd[i])
            gprev = g[i - 2] if i >= 2 else 0.0
            xd.append((-gprev * z[i - 1] - c[i - 1] * z[i] - f[i - 1] * e[ONE] + D(xd[i])) / g[i - 1])
        z.append(e[X(m)] - xd[m])
        gprev = g[m - 2]
        self.form_z = np.array(z[1:])             # (m, nv)
        self.form_xd = np.array(xd[1:])           # x_1d .. x_md, (m, nv)
        self.form_num = -gprev * z[m - 1] - c[m - 1] * z[m] + D(xd[m])

    # ---- shared pieces -------------------------------------------------------------------------
    def _weights(self, i: int, xnext_prev: float) -> np.ndarray:
        if self.const_w is not None:
            return self.const_w
        prev = abs(xnext_prev) if math.isfinite(xnext_prev) else 0.0   # first sample: none yet
        return np.array([1.0, prev, self.gains.g_U[i - 1], 1.0])

    def _bounded_div(self, num: float, g: float) -> float:
        gmin = self.gains.g_min
        if gmin > 0.0 and abs(g) < gmin:
            g = gmin if g >= 0 else -gmin
        if g == 0.0:                     # only reachable as printed (g_min = 0, g_hat = 0)
            return math.copysign(math.inf, num) if num != 0.0 else math.nan
        return num / g

    def _adapt(self, K: np.ndarray, phi: np.ndarray, z: float, i: int, scale: float) -> None:
        gm = self.gains
        K += scale * self.T * gm.Gamma[i - 1] * (phi * z - gm.sigma[i - 1] * K)
        np.clip(K, gm.K_min, gm.K_max, out=K)

    # ---- control law -----------------------------------------------------------------------------
    def control(self, x: np.ndarray, sigma_comp: float, yd: np.ndarray, theta: dict,
                K: np.ndarray, mem: np.ndarray, cf: np.ndarray, adapt: float = 1.0,
                fg_last: tuple[float, float] | None = None) -> dict:
        """Compute ``u`` and advance the adaptive laws.

        Parameters
        ----------
        x : ndarray, shape (m,)
            Estimated state ``x_hat``.
        sigma_comp : float
            Lumped model error to cancel in the last step (0 without extended observer).
        yd : ndarray, shape (m + 1,)
            ``y_d, y_d', ..., y_d^(m)``.
        theta : dict
            ``{i: Theta_i}`` of the identified equations.
        K : ndarray, shape (m, n_w)
            ``K_hat_i`` rows, updated in place (Euler step of (14), clipped).
        mem : ndarray, shape (m + 1,)
            Previous ``x_1d .. x_md, u`` (difference derivative, as-printed weights), updated in place.
        cf : ndarray, shape (m, 2)
            Command-filter states, updated in place.
        adapt : float
            1 to adapt ``K_hat`` this sample, 0 to hold it (anti-windup).
        fg_last : (float, float), optional
            ``(f_m, g_m)`` replacing the identified last-step functions (exact-model baseline).

        Returns
        -------
        dict with ``u``, ``z`` (m,), ``x_d`` (m,: x_1d..x_md), ``f_hat`` and ``g_hat`` (m,).
        """
        m = self.m
        f_hat = np.empty(m)
        g_hat = np.empty(m)
        for i in range(1, m + 1):
            mdl = self.models.get(i)
            if mdl is None:
                f_hat[i - 1] = self.structure.f[i - 1].value
                g_hat[i - 1] = self.structure.g[i - 1].value
            else:
                f_hat[i - 1] = mdl.f_value(x, theta[i])
                g_hat[i - 1] = mdl.g_value(x, theta[i])
        if fg_last is not None:
            f_hat[m - 1], g_hat[m - 1] = fg_last
        if self.analytic:
            v = np.concatenate([x, yd, [1.0]])
            z = self.form_z @ v
            xd = self.form_xd @ v
            num = float(self.form_num @ v) - f_hat[m - 1] - sigma_comp
            if self.vsc_mask[m - 1]:
                w = self._weights(m, mem[m])
                phi = TWO_OVER_PI * math.atan(z[m - 1] / self.gains.mu[m - 1]) * w
                num -= float(K[m - 1, :len(w)] @ phi)
                self._adapt(K[m - 1, :len(w)], phi, z[m - 1], m, adapt)
            u = self._bounded_div(num, g_hat[m - 1])
            mem[:m] = xd
            mem[m] = u
            return {"u": u, "z": z, "x_d": xd, "f_hat": f_hat, "g_hat": g_hat}
        # numerical path: step by step
        z = np.empty(m)
        xd = np.empty(m)
        xd[0] = yd[0]
        xd_dot = yd[1]
        out = 0.0
        for i in range(1, m + 1):
            z[i - 1] = x[i - 1] - xd[i - 1]
            if i > 1:
                xd_dot = self._derivative(i, xd[i - 1], mem, cf)
            gprev = 0.0
            if i > 1:
                gk = self.structure.g[i - 2]
                gprev = gk.value if isinstance(gk, Known) else self.gains.g_U[i - 2]
            num = -gprev * (z[i - 2] if i > 1 else 0.0) - self.gains.c[i - 1] * z[i - 1] \
                - f_hat[i - 1] + xd_dot
            if i == m:
                num -= sigma_comp
            if self.vsc_mask[i - 1]:
                w = self._weights(i, mem[i])
                phi = TWO_OVER_PI * math.atan(z[i - 1] / self.gains.mu[i - 1]) * w
                num -= float(K[i - 1, :len(w)] @ phi)
                self._adapt(K[i - 1, :len(w)], phi, z[i - 1], i, adapt)
            out = self._bounded_div(num, g_hat[i - 1])
            if i < m:
                xd[i] = out
        mem[:m] = xd
        mem[m] = out
        return {"u": out, "z": z, "x_d": xd, "f_hat": f_hat, "g_hat": g_hat}

    def _derivative(self, i: int, xd_now: float, mem: np.ndarray, cf: np.ndarray) -> float:
        """Derivative of the virtual control ``x_id`` (i >= 2) by difference or command filter."""
        if self.gains.derivative == "difference":
            prev = mem[i - 1]
            return 0.0 if not math.isfinite(prev) else (xd_now - prev) / self.T
        q = cf[i - 1]
        if not math.isfinite(q[0]):
            q[:] = (xd_now, 0.0)
        Phi, Gam = self._command_filter
        q[:] = Phi @ q + Gam * xd_now
        return float(q[1])
