"""One-link flexible-joint manipulator of Section 5 of the paper (Table 1), as a pure numerical model.

State and input (Section 5)::

    x1 = theta_l   link angle          [rad]
    x2 = theta_l'  link rate           [rad/s]
    x3 = theta_m   motor angle         [rad]
    x4 = theta_m'  motor rate          [rad/s]
    u  = T         motor torque        [N.m]
    y  = x1

Equations::

    x1' = x2
    x2' = [-k x1 - (m_l a + m_p b) g sin x1 - (c_l + d) x2 + (k/r) x3 + (d/r) x4] / M
    x3' = x4
    x4' = [(k/r) x1 + (d/r) x2 - (k/r^2) x3 - (c_m + d/r^2) x4 + u] / (J_m + J_s/r^2)

with ``M = m_l a^2 + J_l + m_p b^2 + J_p``.

The state is advanced over one communication step with ``u`` held (zero-order hold) by fixed-step
classical RK4 with ``substeps`` sub-steps. Twenty sub-steps of a 0.01 s sample stay within about
2e-9 rad of ``scipy.integrate.solve_ivp`` at tight tolerances over the whole operating range (motor
rates up to 40 rad/s, torques up to 15 N.m); ten sub-steps reach 4e-8 rad there (tests/plant).

:func:`step` runs the compiled twin of the Python reference :func:`step_python` (``_plant.c``, through
:mod:`plant_model._native`) when it is available, and :func:`step_python` otherwise (``NFBC_KERNEL=0``,
no C compiler): the same arithmetic in the same order, so the same bits (tests/plant).

References
----------
The paper, Section 5 and Table 1; g = 9.81 m/s^2.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from fmu_src.core.rk4 import rk4_step

from . import _native

__all__ = ["FlexibleJointParams", "derivatives", "step", "step_python", "true_functions",
           "normal_form_batch"]


@dataclass(frozen=True)
class FlexibleJointParams:
    """Table 1 of the paper (SI units), validated at construction.

    Parameters
    ----------
    a : float  [m]          distance from sprocket centre to link centre of gravity
    b : float  [m]          distance from sprocket centre to payload centre of gravity
    J_m : float  [kg.m^2]   motor inertia
    J_s : float  [kg.m^2]   sprocket inertia
    J_l : float  [kg.m^2]   link inertia
    J_p : float  [kg.m^2]   payload inertia
    m_l : float  [kg]       link mass
    m_p : float  [kg]       payload mass (changed by the scenarios)
    k : float  [N.m/rad]    spring stiffness (the paper's table says N/m)
    d : float  [N.m.s/rad]  spring internal damping
    c_m : float  [N.m.s/rad] viscous friction at the motor bearing
    c_l : float  [N.m.s/rad] viscous friction at the joint bearing
    r : float  [-]          gear ratio
    g : float  [m/s^2]      gravity
    """

    a: float = 0.09443
    b: float = 0.254
    J_m: float = 0.000525
    J_s: float = 0.00005
    J_l: float = 0.07
    J_p: float = 0.0005
    m_l: float = 3.545
    m_p: float = 1.0
    k: float = 6.77
    d: float = 0.001507
    c_m: float = 0.02
    c_l: float = 0.01
    r: float = 5.3
    g: float = 9.81

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise TypeError(f"plant parameter {f.name}={value!r}: must be a real number")
            if not math.isfinite(value):
                raise ValueError(f"plant parameter {f.name}={value!r}: must be finite")
            strictly_positive = f.name in {"J_m", "J_s", "J_l", "m_l", "k", "r", "a"}
            if strictly_positive and value <= 0.0:
                raise ValueError(f"plant parameter {f.name}={value!r}: must be > 0")
            if not strictly_positive and value < 0.0:
                raise ValueError(f"plant parameter {f.name}={value!r}: must be >= 0")

    def with_(self, **changes) -> "FlexibleJointParams":
        """Return a validated copy with some values changed (e.g. a new payload ``m_p``)."""
        return replace(self, **changes)

    @property
    def M(self) -> float:
        """Link-side inertia ``m_l a^2 + J_l + m_p b^2 + J_p`` [kg.m^2]."""
        return self.m_l * self.a**2 + self.J_l + self.m_p * self.b**2 + self.J_p

    @property
    def J_eq(self) -> float:
        """Motor-side inertia ``J_m + J_s / r^2`` [kg.m^2]."""
        return self.J_m + self.J_s / self.r**2


def derivatives(x, u: float, p: FlexibleJointParams, sin=math.sin) -> np.ndarray:
    """Right-hand side of the Section 5 equations.

    Parameters
    ----------
    x : array_like, shape (4,) or (4, N)  [rad, rad/s, rad, rad/s]
    u : float or ndarray (N,)  [N.m]
    p : FlexibleJointParams
    sin : callable
        ``math.sin`` for one state; ``np.sin`` for a batch of states (columns of ``x``).

    Returns
    -------
    ndarray, shape (4,) or (4, N)
    """
    x1, x2, x3, x4 = x
    k, d, r = p.k, p.d, p.r
    dx2 = (-k * x1 - (p.m_l * p.a + p.m_p * p.b) * p.g * sin(x1) - (p.c_l + d) * x2
           + (k / r) * x3 + (d / r) * x4) / p.M
    dx4 = ((k / r) * x1 + (d / r) * x2 - (k / r**2) * x3 - (p.c_m + d / r**2) * x4 + u) / p.J_eq
    return np.array([x2, dx2, x4, dx4])


def _checked(x, u: float, h: float, substeps: int) -> np.ndarray:
    """``x`` as a float array, after the checks of :func:`step` (ValueError naming the bad value)."""
    if not (h > 0.0 and math.isfinite(h)):
        raise ValueError(f"step size h={h!r}: must be finite and > 0")
    if substeps < 1:
        raise ValueError(f"substeps={substeps!r}: must be >= 1")
    x = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(x)) or not math.isfinite(u):
        raise ValueError(f"plant state {x!r} or input u={u!r} is not finite")
    return x


def _coefficients(p: FlexibleJointParams) -> tuple[float, ...]:
    """``(k, grav, c2, kr, dr, M, kr2, c4, J)`` of :func:`step_python`, by the same expressions."""
    k, d, r = p.k, p.d, p.r
    grav = (p.m_l * p.a + p.m_p * p.b) * p.g
    c2, kr, dr, M = p.c_l + d, k / r, d / r, p.M
    kr2, c4, J = k / r**2, p.c_m + d / r**2, p.J_eq
    return k, grav, c2, kr, dr, M, kr2, c4, J


def step(x, u: float, h: float, p: FlexibleJointParams, substeps: int = 20) -> np.ndarray:
    """Advance the state over ``h`` seconds with ``u`` held, by ``substeps`` classical RK4 steps.

    The compiled twin of :func:`step_python` when available (bit-identical), else that function.

    Parameters
    ----------
    x : array_like, shape (4,)
    u : float  [N.m], held over the step
    h : float  [s], > 0
    p : FlexibleJointParams
    substeps : int, >= 1

    Returns
    -------
    ndarray, shape (4,)

    Raises
    ------
    ValueError
        ``h`` not finite and > 0, ``substeps`` < 1, or a non-finite state or input.
    """
    return _STEP(x, u, h, p, substeps)


def step_python(x, u: float, h: float, p: FlexibleJointParams,
                substeps: int = 20) -> np.ndarray:
    """The reference of :func:`step` in Python (same arguments, results and errors)."""
    x = _checked(x, u, h, substeps)
    # The arithmetic of derivatives() on plain floats per stage (bit-identical with it and _plant.c).
    k, d, r = p.k, p.d, p.r
    grav = (p.m_l * p.a + p.m_p * p.b) * p.g
    c2, kr, dr, M = p.c_l + d, k / r, d / r, p.M
    kr2, c4, J = k / r**2, p.c_m + d / r**2, p.J_eq
    sin = math.sin

    def f(_c, x):
        x1, x2, x3, x4 = x.tolist()
        return np.array((x2, (-k * x1 - grav * sin(x1) - c2 * x2 + kr * x3 + dr * x4) / M,
                         x4, (kr * x1 + dr * x2 - kr2 * x3 - c4 * x4 + u) / J))

    x = np.array(x, dtype=float)
    dt = h / substeps
    for _ in range(substeps):
        x = rk4_step(f, x, dt)
    return x


_STEP = _native.CompiledStep("nfbc_flexible_joint_step", 4, _coefficients, step_python)


def true_functions(x, p: FlexibleJointParams) -> dict[str, float]:
    """The plant's functions of class (1) at state ``x`` (physical coordinates) and of its normal form.

    Returns ``f2, g2, f4, g4`` with ``x2' = f2 + g2 x3`` and ``x4' = f4 + g4 u`` (the d/r x4 term of
    x2' is part of f2), and ``alpha, beta`` of the normal form ``y'''' = alpha + beta u`` obtained
    by differentiating ``y = x1`` four times (``beta = g2 g4`` up to the small d/r coupling).
    """
    x1, x2, x3, x4 = (float(v) for v in x)
    k, d, r = p.k, p.d, p.r
    g2 = k / (r * p.M)
    f2 = (-k * x1 - (p.m_l * p.a + p.m_p * p.b) * p.g * math.sin(x1) - (p.c_l + d) * x2
          + (d / r) * x4) / p.M
    g4 = 1.0 / p.J_eq
    f4 = ((k / r) * x1 + (d / r) * x2 - (k / r**2) * x3 - (p.c_m + d / r**2) * x4) / p.J_eq
    # Normal form: y'' = F(x) = f2 + g2 x3; y''' = dF/dx . x'; y'''' = d/dt y'''.
    alpha, beta = _normal_form(np.array([x1, x2, x3, x4]), p)
    return {"f2": f2, "g2": g2, "f4": f4, "g4": g4, "alpha": alpha, "beta": beta}


def _normal_form(x: np.ndarray, p: FlexibleJointParams) -> tuple[float, float]:
    """alpha(x), beta(x) with y'''' = alpha + beta u, by exact differentiation of the model.

    y''' = grad(F2) . xdot with F2 = x2'; y'''' = d/dt (grad(F2) . xdot). Written out for this plant.
    """
    k, d, r, M, J = p.k, p.d, p.r, p.M, p.J_eq
    G = (p.m_l * p.a + p.m_p * p.b) * p.g
    x1, x2, x3, x4 = x
    # F2 = (-k x1 - G sin x1 - c x2 + (k/r) x3 + (d/r) x4)/M, c = c_l + d
    c = p.c_l + d
    xd = derivatives(x, 0.0, p)          # drift part (u = 0)
    bu = np.array([0.0, 0.0, 0.0, 1.0 / J])  # input direction
    gradF2 = np.array([-k - G * math.cos(x1), -c, k / r, d / r]) / M
    # y''' = gradF2 . (xd + bu u); it contains u through gradF2[3] * u / J (the d/r term).
    # Neglecting that (d/r small) y''' = gradF2 . xd and y'''' = d/dt(gradF2 . xd):
    #   = (d gradF2/dt) . xd + gradF2 . (Jac(xd) (xd + bu u))
    hessF2_11 = G * math.sin(x1) / M
    jac = np.zeros((4, 4))
    jac[0, 1] = 1.0
    jac[1] = gradF2
    jac[2, 3] = 1.0
    jac[3] = np.array([k / r, d / r, -k / r**2, -(p.c_m + d / r**2)]) / J
    alpha = hessF2_11 * x2 * xd[0] + gradF2 @ (jac @ xd)
    beta = float(gradF2 @ (jac @ bu))
    return float(alpha), beta


def normal_form_batch(x, p: FlexibleJointParams) -> tuple[np.ndarray, np.ndarray]:
    """``alpha`` and ``beta`` of :func:`true_functions` for a batch of states (columns of ``x``).

    The arithmetic of :func:`_normal_form` on arrays, its matrix products written out (the same
    values to rounding; a figure of a 11,000-sample run needs them at every sample).

    Parameters
    ----------
    x : array_like, shape (4, N)  [rad, rad/s, rad, rad/s]
    p : FlexibleJointParams

    Returns
    -------
    alpha, beta : ndarray, shape (N,)
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] != 4:
        raise ValueError(f"x: expected shape (4, N), got {x.shape}")
    k, d, r, M, J = p.k, p.d, p.r, p.M, p.J_eq
    G = (p.m_l * p.a + p.m_p * p.b) * p.g
    c = p.c_l + d
    x1, x2 = x[0], x[1]
    xd = derivatives(x, 0.0, p, sin=np.sin)        # drift part (u = 0), shape (4, N)
    g1 = (-k - G * np.cos(x1)) / M                 # gradF2 = (g1, g2, g3, g4)
    g2, g3, g4 = -c / M, (k / r) / M, (d / r) / M
    j4 = np.array([k / r, d / r, -k / r**2, -(p.c_m + d / r**2)]) / J   # last row of Jac(xd)
    jac_xd = (xd[1], g1 * xd[0] + g2 * xd[1] + g3 * xd[2] + g4 * xd[3], xd[3], j4 @ xd)
    alpha = (G * np.sin(x1) / M) * x2 * xd[0] + (g1 * jac_xd[0] + g2 * jac_xd[1]
                                                 + g3 * jac_xd[2] + g4 * jac_xd[3])
    beta = g2 * (g4 / J) + g3 / J + g4 * (j4[3] / J)   # gradF2 . Jac(xd) bu, bu = (0, 0, 0, 1/J)
    return alpha, np.full(x.shape[1], beta)
