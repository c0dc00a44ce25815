"""Single-link arm driven by a DC motor whose current is a state (class (1) with m = 3).

State, input, output::

    x1 = theta   link angle        [rad]
    x2 = omega   link rate         [rad/s]
    x3 = i       armature current  [A]
    u  = V       armature voltage  [V]
    y  = x1

Equations (direct drive, link of mass m at distance l, angle from the hanging position)::

    x1' = x2
    x2' = (K x3 - b x2 - m g l sin x1) / J_t,     J_t = J + m l^2
    x3' = (u - R x3 - K x2) / L

The motor is the DC motor of the University of Michigan "Control Tutorials for MATLAB and Simulink"
(CTMS), "DC Motor Speed: System Modeling": J = 0.01 kg.m^2, b = 0.1 N.m.s, K = Ke = Kt = 0.01 V/(rad/s)
= N.m/A, R = 1 Ohm, L = 0.5 H. The link (m = 0.05 kg at l = 0.2 m) is this project's choice: the
gravity torque (0.098 N.m at most) then needs up to about 10 A, i.e. 10 V, at the motor.

Normal form ``zeta = (y, y', y'')``: ``zeta3' = alpha(zeta) + beta u`` with ``beta = K / (J_t L)``.

:func:`step` runs the compiled twin of the Python reference :func:`step_python` (``_plant.c``, through
:mod:`plant_model._native`) when it is available, and :func:`step_python` otherwise (``NFBC_KERNEL=0``,
no C compiler): the same arithmetic in the same order, so the same bits (tests/plant).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from fmu_src.core.rk4 import rk4_step

from . import _native

__all__ = ["DcMotorArmParams", "derivatives", "step", "step_python", "to_normal_form",
           "exact_model"]


@dataclass(frozen=True)
class DcMotorArmParams:
    """Motor (CTMS) and link parameters, SI units, validated at construction."""

    J: float = 0.01      # rotor inertia [kg.m^2]
    b: float = 0.1       # viscous friction [N.m.s]
    K: float = 0.01      # torque / back-emf constant [N.m/A]
    R: float = 1.0       # armature resistance [Ohm]
    L: float = 0.5       # armature inductance [H]
    m: float = 0.05      # link mass [kg]
    l: float = 0.2       # distance of the link's centre of mass [m]
    g: float = 9.81      # gravity [m/s^2]

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"plant parameter {f.name}={v!r}: must be a finite real number")
            if f.name in ("J", "K", "R", "L") and v <= 0:
                raise ValueError(f"plant parameter {f.name}={v!r}: must be > 0")
            if v < 0:
                raise ValueError(f"plant parameter {f.name}={v!r}: must be >= 0")

    def with_(self, **changes) -> "DcMotorArmParams":
        return replace(self, **changes)

    @property
    def J_t(self) -> float:
        return self.J + self.m * self.l**2


def derivatives(x, u: float, p: DcMotorArmParams, sin=math.sin) -> np.ndarray:
    """Right-hand side, shape (3,); for a batch of states (``x`` of shape (3, N)) with
    ``sin=np.sin``."""
    th, om, i = x
    dom = (p.K * i - p.b * om - p.m * p.g * p.l * sin(th)) / p.J_t
    di = (u - p.R * i - p.K * om) / p.L
    return np.array([om, dom, di])



def _coefficients(p: DcMotorArmParams) -> tuple[float, ...]:
    """``(K, b, m g l, J_t, R, L)``: what :func:`derivatives` computes from ``p``, in its order."""
    return p.K, p.b, p.m * p.g * p.l, p.J_t, p.R, p.L


def step(x, u: float, h: float, p: DcMotorArmParams, substeps: int = 10) -> np.ndarray:
    """Advance over ``h`` with ``u`` held (classical RK4, ``substeps`` sub-steps).

    The compiled twin of :func:`step_python` when available (bit-identical), else that function.

    Parameters
    ----------
    x : array_like, shape (3,)
    u : float  [V], held over the step
    h : float  [s], > 0
    p : DcMotorArmParams
    substeps : int, >= 1

    Returns
    -------
    ndarray, shape (3,)
    """
    return _STEP(x, u, h, p, substeps)


def step_python(x, u: float, h: float, p: DcMotorArmParams, substeps: int = 10) -> np.ndarray:
    """The reference of :func:`step` in Python (same arguments, results and errors)."""
    if not (h > 0.0 and math.isfinite(h)):
        raise ValueError(f"step size h={h!r}: must be finite and > 0")
    x = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(x)) or not math.isfinite(u):
        raise ValueError(f"plant state {x!r} or input u={u!r} is not finite")
    dt = h / substeps
    for _ in range(substeps):
        x = rk4_step(lambda _c, x: derivatives(x, u, p), x, dt)
    return x


_STEP = _native.CompiledStep("nfbc_dc_motor_arm_step", 3, _coefficients, step_python)


def to_normal_form(x, p: DcMotorArmParams) -> np.ndarray:
    """``zeta = (theta, omega, omega')``."""
    return np.array([x[0], x[1], derivatives(x, 0.0, p)[1]])


def exact_model(p: DcMotorArmParams):
    """``model(zeta) -> (drift, beta)`` of the normal form (exact-model baseline).

    The model declares ``kernel_plant = ("dc_motor_arm", {parameter: value})``: the compiled
    kernel (``fmu_src/core/_kernel.c``) has this arithmetic too, and the controller then runs it
    there, told these parameters (fmu_src.core.kernel.KernelModel).
    """
    G = p.m * p.g * p.l

    def model(zeta):
        th, om, a = zeta
        i = (p.J_t * a + p.b * om + G * math.sin(th)) / p.K
        alpha = (p.K * (-p.R * i - p.K * om) / p.L - p.b * a - G * math.cos(th) * om) / p.J_t
        return np.array([om, a, alpha]), p.K / (p.J_t * p.L)
    model.kernel_plant = ("dc_motor_arm", {f.name: getattr(p, f.name) for f in fields(p)})
    return model
