"""FMI 2.0 co-simulation slave of the one-link flexible-joint manipulator (Section 5, Table 1).

A thin wrapper of :mod:`plant_model.flexible_joint`: ``fmi2DoStep(t, h)`` advances the state over
``[t, t + h]`` with the input torque ``u`` held (zero-order hold), by classical RK4 sub-steps of
the pure model's :func:`~plant_model.flexible_joint.step`: ``substeps`` per 0.01 s, at
least one per step (plant_model.stepping.substeps_for), so any communication step is integrated
with sub-steps of at most 0.01 s / ``substeps``, and a step of 0.01 s / j gives the states of the
0.01 s step at its multiples, bit for bit.

Variables
---------
input  u                    motor torque T  [N.m]
output y = x[1]             link angle  [rad]
output x[1] .. x[4]         theta_l [rad], theta_l' [rad/s], theta_m [rad], theta_m' [rad/s]
output f2, g2, f4, g4       the plant's functions of class (1): x2' = f2 + g2 x3, x4' = f4 + g4 u
output alpha, beta          its normal form y'''' = alpha + beta u (for comparison with identified values)
parameters                  every Table 1 value (a, b, J_m, J_s, J_l, J_p, m_l, m_p, k, d, c_m, c_l,
                            r, g); ``m_p`` and ``k`` are tunable (payload and spring steps), the others
                            fixed; ``x0[1..4]`` the initial state (0.01, as in the paper);
                            ``substeps`` (Integer) RK4 sub-steps per 0.01 s.

Parameter values set before ``fmi2ExitInitializationMode`` are validated there (the error names the
parameter, its value and the rule); a change of ``m_p`` or ``k`` between steps takes effect in the next
step, and an invalid one makes that step fail (fmi2Discard, state kept) with a logged message.

Accuracy: with the default 20 sub-steps one 0.01 s step agrees with ``solve_ivp`` (DOP853,
rtol = atol = 1e-12) to better than 1e-8 rad over |x4| <= 40 rad/s, |u| <= 15 N.m (tests/plant).
"""
from __future__ import annotations

from dataclasses import fields

import numpy as np

from fmu_src.fmi.slave import tunable
from pythonfmu.enums import Fmi2Causality

from .plant_slave import MAX_SUBSTEPS, PlantSlave
from .flexible_joint import FlexibleJointParams, step, true_functions

__all__ = ["FlexibleJointPlant"]

PAR = Fmi2Causality.parameter
OUT = Fmi2Causality.output

# name -> (unit, description); the defaults come from FlexibleJointParams (Table 1).
_TABLE_1 = {
    "a": ("m", "distance from sprocket centre to link centre of gravity"),
    "b": ("m", "distance from sprocket centre to payload centre of gravity"),
    "J_m": ("kg.m2", "motor inertia"),
    "J_s": ("kg.m2", "sprocket inertia"),
    "J_l": ("kg.m2", "link inertia"),
    "J_p": ("kg.m2", "payload inertia"),
    "m_l": ("kg", "link mass"),
    "m_p": ("kg", "payload mass"),
    "k": ("N.m/rad", "spring stiffness"),
    "d": ("N.m.s/rad", "spring internal damping"),
    "c_m": ("N.m.s/rad", "viscous friction coefficient at the motor bearing"),
    "c_l": ("N.m.s/rad", "viscous friction coefficient at the joint bearing"),
    "r": (None, "gear ratio"),
    "g": ("m/s2", "gravitational acceleration"),
}
_TUNABLE = frozenset({"m_p", "k"})
_STATE_UNITS = ("rad", "rad/s", "rad", "rad/s")
_STATE_NAMES = ("link angle theta_l", "link rate theta_l'", "motor angle theta_m",
                "motor rate theta_m'")
_FUNCTIONS = {
    "f2": ("rad/s2", "true f2 of class (1): x2' = f2 + g2 x3"),
    "g2": ("1/s2", "true g2 of class (1): k/(r M)"),
    "f4": ("rad/s2", "true f4 of class (1): x4' = f4 + g4 u"),
    "g4": ("rad/(N.m.s2)", "true g4 of class (1): 1/(J_m + J_s/r^2)"),
    "alpha": ("rad/s4", "true alpha of the normal form y'''' = alpha + beta u"),
    "beta": ("rad/(N.m.s4)", "true beta of the normal form y'''' = alpha + beta u"),
}
assert set(_TABLE_1) == {f.name for f in fields(FlexibleJointParams)}


class FlexibleJointPlant(PlantSlave):
    """The Section 5 plant as an FMI 2.0 co-simulation slave (see the module docstring)."""

    params_type = FlexibleJointParams
    parameter_names = tuple(_TABLE_1)
    tunable_names = _TUNABLE
    integrate = staticmethod(step)
    state_outputs = {"y": 0, "x[1]": 0, "x[2]": 1, "x[3]": 2, "x[4]": 3}

    description = ("One-link flexible-joint manipulator of Section 5 (Table 1); RK4 with the "
                   "input torque held over each communication step")
    author = "nfbc project"
    version = "0.1.0"
    state_attributes = ("x", "u", "x0", "substeps", *_TABLE_1)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        defaults = FlexibleJointParams()
        for name in _TABLE_1:
            setattr(self, name, float(getattr(defaults, name)))
        self.x0 = np.full(4, 0.01)
        self.substeps = 20
        self.u = 0.0
        self.x = self.x0.copy()
        self._p = defaults
        self._cache: tuple[bytes, dict[str, float]] | None = None

        self.real("u", causality=Fmi2Causality.input, variability=None, unit="N.m",
                  description="motor torque T, held over each communication step")
        self.real("y", causality=OUT, unit="rad", description="measured output y = x1 (link angle)",
                  getter=lambda: float(self.x[0]), initial_depends=["x0[1]"])
        self.real_array("x", "x", 4, causality=OUT, unit=list(_STATE_UNITS),
                        description=[f"x{i + 1}: {n}" for i, n in enumerate(_STATE_NAMES)],
                        initial_depends=lambda i: [f"x0[{i}]"])
        for name, (unit, text) in _FUNCTIONS.items():
            self.real(name, causality=OUT, unit=unit, description=text,
                      getter=lambda name=name: self._functions()[name])
        for name, (unit, text) in _TABLE_1.items():
            self.real(name, causality=PAR, variability=tunable(name in _TUNABLE), unit=unit,
                      min=0.0, description=f"{text} (Table 1)")
        self.real_array("x0", "x0", 4, causality=PAR, variability=tunable(False),
                        unit=list(_STATE_UNITS),
                        description=[f"initial x{i + 1}: {n}" for i, n in enumerate(_STATE_NAMES)])
        self.integer("substeps", causality=PAR, variability=tunable(False), min=1,
                     max=MAX_SUBSTEPS,
                     description="classical RK4 sub-steps per 0.01 s: a communication step h "
                                 "takes ceil(h substeps / 0.01 s) equal sub-steps, at least one")

    # -- helpers -----------------------------------------------------------------------------
    def _functions(self) -> dict[str, float]:
        key = self.x.tobytes() + np.array([self._p.m_p, self._p.k]).tobytes()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, true_functions(self.x, self._p))
        return self._cache[1]
