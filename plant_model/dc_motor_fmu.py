"""FMI 2.0 co-simulation slave of the single-link arm on a DC motor (m = 3, plant_model.dc_motor_arm).

A thin wrapper of :mod:`plant_model.dc_motor_arm`: ``fmi2DoStep(t, h)`` advances the state over
``[t, t + h]`` with the armature voltage ``u`` held (zero-order hold), by classical RK4 sub-steps of
the pure model's :func:`~plant_model.dc_motor_arm.step`: ``substeps`` per 0.01 s, at
least one per step (plant_model.stepping.substeps_for), so any communication step is integrated
with sub-steps of at most 0.01 s / ``substeps``, and a step of 0.01 s / j gives the states of the
0.01 s step at its multiples, bit for bit.

Variables
---------
input  u                    armature voltage V  [V]
output y = x[1]             link angle  [rad]
output x[1] .. x[3]         theta [rad], omega [rad/s], armature current i [A]
output alpha, beta          the normal form y''' = alpha + beta u (to compare with identified values)
parameters                  J, b, K, R, L (CTMS motor), m, l (link), g; ``m`` (link mass) is tunable
                            (the scenario's load steps), the others fixed; ``x0[1..3]`` the initial
                            state (0.01 each, as the in-process simulator); ``substeps`` (Integer)
                            RK4 sub-steps per 0.01 s (default 10, as
                            :func:`plant_model.dc_motor_arm.step`).

Parameter values set before ``fmi2ExitInitializationMode`` are validated there (the error names the
parameter, its value and the rule); a change of ``m`` between steps takes effect in the next step,
and an invalid one makes that step fail (fmi2Discard, state kept) with a logged message.

Accuracy: ten sub-steps of a 0.01 s step agree with ``solve_ivp`` (rtol = atol = 1e-12) to better
than 1e-8 (tests/core/test_generic_order.py).
"""
from __future__ import annotations

from dataclasses import fields

import numpy as np

from fmu_src.fmi.slave import tunable
from pythonfmu.enums import Fmi2Causality

from .plant_slave import MAX_SUBSTEPS, PlantSlave
from .dc_motor_arm import DcMotorArmParams, exact_model, step, to_normal_form

__all__ = ["DcMotorArm"]

PAR = Fmi2Causality.parameter
OUT = Fmi2Causality.output

# name -> (unit, description); the defaults come from DcMotorArmParams.
_PARAMETERS = {
    "J": ("kg.m2", "rotor inertia (CTMS DC motor)"),
    "b": ("N.m.s/rad", "viscous friction of the motor (CTMS)"),
    "K": ("N.m/A", "torque constant = back-emf constant [V.s/rad] (CTMS)"),
    "R": ("Ohm", "armature resistance (CTMS)"),
    "L": ("H", "armature inductance (CTMS)"),
    "m": ("kg", "link mass"),
    "l": ("m", "distance of the link's centre of mass from the axis"),
    "g": ("m/s2", "gravitational acceleration"),
}
_TUNABLE = frozenset({"m"})
_STATE_UNITS = ("rad", "rad/s", "A")
_STATE_NAMES = ("link angle theta", "link rate omega", "armature current i")
assert set(_PARAMETERS) == {f.name for f in fields(DcMotorArmParams)}


class DcMotorArm(PlantSlave):
    """The DC-motor arm as an FMI 2.0 co-simulation slave (see the module docstring)."""

    params_type = DcMotorArmParams
    parameter_names = tuple(_PARAMETERS)
    tunable_names = _TUNABLE
    integrate = staticmethod(step)

    description = ("Single-link arm on a DC motor (CTMS motor parameters), armature current as "
                   "state (m = 3); RK4 with the input voltage held over each communication step")
    author = "nfbc project"
    version = "0.1.0"
    state_attributes = ("x", "u", "x0", "substeps", *_PARAMETERS)
    extra_units = {
        "A": {"A": 1},
        "V": {"kg": 1, "m": 2, "s": -3, "A": -1},
        "Ohm": {"kg": 1, "m": 2, "s": -3, "A": -2},
        "H": {"kg": 1, "m": 2, "s": -2, "A": -2},
        "N.m/A": {"kg": 1, "m": 2, "s": -2, "A": -1},
        "rad/(V.s3)": {"rad": 1, "kg": -1, "m": -2, "A": 1},
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        defaults = DcMotorArmParams()
        for name in _PARAMETERS:
            setattr(self, name, float(getattr(defaults, name)))
        self.x0 = np.full(3, 0.01)
        self.substeps = 10
        self.u = 0.0
        self.x = self.x0.copy()
        self._p = defaults
        self._cache: tuple[bytes, tuple[float, float]] | None = None

        self.real("u", causality=Fmi2Causality.input, variability=None, unit="V",
                  description="armature voltage, held over each communication step")
        self.real("y", causality=OUT, unit="rad", description="measured output y = x1 (link angle)",
                  getter=lambda: float(self.x[0]), initial_depends=["x0[1]"])
        self.real_array("x", "x", 3, causality=OUT, unit=list(_STATE_UNITS),
                        description=[f"x{i + 1}: {n}" for i, n in enumerate(_STATE_NAMES)],
                        initial_depends=lambda i: [f"x0[{i}]"])
        self.real("alpha", causality=OUT, unit="rad/s3",
                  description="true alpha of the normal form y''' = alpha + beta u",
                  getter=lambda: self._normal_form()[0])
        self.real("beta", causality=OUT, unit="rad/(V.s3)",
                  description="true beta = K/(J_t L) of the normal form y''' = alpha + beta u",
                  getter=lambda: self._normal_form()[1])
        for name, (unit, text) in _PARAMETERS.items():
            self.real(name, causality=PAR, variability=tunable(name in _TUNABLE), unit=unit,
                      min=0.0, description=text)
        self.real_array("x0", "x0", 3, causality=PAR, variability=tunable(False),
                        unit=list(_STATE_UNITS),
                        description=[f"initial x{i + 1}: {n}" for i, n in enumerate(_STATE_NAMES)])
        self.integer("substeps", causality=PAR, variability=tunable(False), min=1,
                     max=MAX_SUBSTEPS,
                     description="classical RK4 sub-steps per 0.01 s: a communication step h "
                                 "takes ceil(h substeps / 0.01 s) equal sub-steps, at least one")

    # -- helpers -----------------------------------------------------------------------------
    def _normal_form(self) -> tuple[float, float]:
        key = self.x.tobytes() + np.array([self._p.m]).tobytes()
        if self._cache is None or self._cache[0] != key:
            zeta = to_normal_form(self.x, self._p)
            drift, beta = exact_model(self._p)(zeta)
            self._cache = (key, (float(drift[2]), float(beta)))
        return self._cache[1]
