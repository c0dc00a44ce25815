"""FMI 2.0 co-simulation slave of the exact-model baseline: the adaptive controller's observer (12)
and backstepping law, given the plant's true normal-form functions instead of the identified ones.

It is :class:`fmu_src.controller_fmu.NeuroFuzzyController` (same variables, parameters, time base
and commissioning phase, so a scenario runs unchanged with it) whose controller is
``fmu_src.core.stack.Controller(config, model=exact)``, ``exact(x_hat) -> (drift, g_m)`` from
:func:`plant_model.normal_form.exact_model` (flexible joint) or
:func:`plant_model.dc_motor_arm.exact_model` (DC-motor arm).

**This baseline is told the plant.** It knows every plant parameter and must be told when one
changes: the parameters below mirror the plant FMU's, and a scenario (``nfbc compare`` does this)
sets them when it sets the plant's. It is the anchor of what the control law achieves with a perfect
model, not a competitor that works from ``y`` alone. (The identifier still runs and its values are
still reported as f_hat/g_hat, but neither the observer nor the control law uses them.)

Additional parameters
---------------------
plant       "flexible_joint" (default) or "dc_motor_arm": which model; its order must be the
            configuration's m.
a .. g      the flexible joint's parameters (Table 1, names of FlexibleJointPlant); ``m_p``, ``k``
            tunable.
dc.J .. dc.g  the DC-motor arm's (names of DcMotorArm, prefixed ``dc.``; its ``b`` is another
            quantity than the flexible joint's); ``dc.m`` tunable.

A change of a tunable one between steps acts from the next step; a fixed one cannot change after
initialisation (the step is discarded, state kept).
"""
from __future__ import annotations

from dataclasses import fields

from pythonfmu.enums import Fmi2Causality, Fmi2Variability

from fmu_src.controller_fmu import NeuroFuzzyController, base_config
from fmu_src.core.stack import Controller
from fmu_src.core.structure import Known
from fmu_src.fmi.slave import tunable

from . import dc_motor_arm, flexible_joint, normal_form
from .dc_motor_fmu import _PARAMETERS as _DC_PARAMETERS
from .dc_motor_fmu import DcMotorArm
from .plant_fmu import _TABLE_1

__all__ = ["ExactModelController", "PLANTS"]

# plant -> (parameter class, exact normal-form model factory, order, FMU variable prefix,
#           tunable parameters, {name: (unit, description)})
PLANTS = {
    "flexible_joint": (flexible_joint.FlexibleJointParams, normal_form.exact_model, 4, "",
                       frozenset({"m_p", "k"}), _TABLE_1),
    "dc_motor_arm": (dc_motor_arm.DcMotorArmParams, dc_motor_arm.exact_model, 3, "dc.",
                     frozenset({"m"}), _DC_PARAMETERS),
}


class ExactModelController(NeuroFuzzyController):
    """The exact-model baseline as an FMI 2.0 co-simulation slave (see the module docstring)."""

    description = ("Exact-model baseline: the adaptive controller's observer and backstepping law "
                   "with the plant's true normal-form functions (told the plant parameters)")
    state_attributes = NeuroFuzzyController.state_attributes + ("plant", "told")
    extra_units = DcMotorArm.extra_units

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.plant = "flexible_joint"
        self.told: dict[str, float] = {}
        self._p = None
        self._exact = None
        self.string("plant", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                    description="plant whose exact model is used: 'flexible_joint' or "
                                "'dc_motor_arm'")
        for kind, (cls, _, _, prefix, tunables, texts) in PLANTS.items():
            defaults = cls()
            for f in fields(cls):
                name = prefix + f.name
                self.told[name] = float(getattr(defaults, f.name))
                unit, text = texts[f.name]
                self.real(name, causality=Fmi2Causality.parameter,
                          variability=tunable(f.name in tunables), unit=unit, min=0.0,
                          description=f"{kind.replace('_', ' ')} plant: {text}",
                          getter=lambda name=name: self.told[name],
                          setter=lambda v, name=name: self.told.__setitem__(name, v))

    # -- the told plant ----------------------------------------------------------------------
    def _plant_params(self):
        if self.plant not in PLANTS:
            raise ValueError(f"parameter plant={self.plant!r}: must be one of {sorted(PLANTS)}")
        cls, factory, _, prefix, _, _ = PLANTS[self.plant]
        values = {}
        for f in fields(cls):
            v = self.told[prefix + f.name]
            values[f.name] = float(v) if isinstance(v, (int, float)) else v
        return cls(**values), factory

    def _configure(self):
        chosen = {name: self.params[name] for name in self.host_set}
        cfg = base_config(self.base).with_parameters(chosen)
        order = PLANTS[self.plant][2] if self.plant in PLANTS else None
        if order is not None and cfg.structure.m != order:
            raise ValueError(f"parameter plant={self.plant!r} has order {order}, configuration "
                             f"{self.base!r} has m = {cfg.structure.m}")
        s = cfg.structure
        if not all(isinstance(s.f[i], Known) and s.f[i].value == 0.0 and isinstance(s.g[i], Known)
                   and s.g[i].value == 1.0 for i in range(s.m - 1)):
            raise ValueError(f"configuration {self.base!r} is not in normal-form coordinates "
                             "(f_i = 0, g_i = 1 for i < m); the exact model is")
        self._configured_base = self.base
        return cfg, Controller(cfg, model=_ToldModel(self)), chosen

    # -- ProjectSlave hooks ------------------------------------------------------------------
    def initialize(self):
        p, factory = self._plant_params()
        self._p, self._exact = p, factory(p)
        super().initialize()

    def advance(self, t, h):
        cls, factory, _, prefix, tunables, _ = PLANTS[self.plant]
        changed = [f.name for f in fields(cls)
                   if self.told[prefix + f.name] != getattr(self._p, f.name)]
        saved = (self._p, self._exact)
        if changed:
            fixed = [n for n in changed if n not in tunables]
            if fixed:
                raise ValueError(f"parameter {prefix}{fixed[0]}={self.told[prefix + fixed[0]]!r}: "
                                 "is fixed, it cannot change after initialization")
            p, factory = self._plant_params()
            self._p, self._exact = p, factory(p)
        try:
            super().advance(t, h)
        except Exception:
            self._p, self._exact = saved
            raise

    def after_restore(self):
        if self._initialized:
            p, factory = self._plant_params()
            self._p, self._exact = p, factory(p)
        super().after_restore()


class _ToldModel:
    """The model the controller is given: the slave's current exact model (replaced when a told
    parameter changes), and its ``kernel_plant`` (the plant kind and told parameters by which the
    compiled kernel runs the same model)."""

    __slots__ = ("_slave",)

    def __init__(self, slave: ExactModelController):
        self._slave = slave

    def __call__(self, zeta):
        return self._slave._exact(zeta)

    @property
    def kernel_plant(self):
        return self._slave._exact.kernel_plant
