"""What the project's plant FMUs share: parameter handling, validation and the step with u held.

A plant slave names its parameter dataclass, the names of its parameters, which of them are tunable
and its integrator ``step(x, u, h, params, substeps)``; it registers its own variables. Any
communication step ``h`` is integrated with sub-steps of bounded size: the parameter ``substeps``
counts RK4 sub-steps per 0.01 s (:func:`plant_model.stepping.substeps_for`). Its derived
outputs may cache on ``self._cache``, which is cleared whenever the state or parameters may change.

Each name of ``parameter_names`` is a :class:`_Parameter` attribute of the class: a plain value whose
every assignment (through fmi2SetReal, a state restore or Python) marks the parameters dirty, so that
a step compares the attributes with the parameters in use only after an assignment, instead of
reading every parameter in every step. Which changes are accepted is unchanged: a tunable value takes
effect in the next step, validated; a fixed one makes every later step fail.
"""
from __future__ import annotations

import math

import numpy as np

from fmu_src.fmi.slave import ProjectSlave

from .stepping import substeps_for

__all__ = ["PlantSlave", "MAX_SUBSTEPS"]

# RK4 sub-steps per 0.01 s: 10^5 are 1e-7 s each, where the truncation error (~ (h/n)^4) is far
# below rounding; more only cost time (10^5 take about 10 ms in C, 1 s in Python, per 0.01 s).
MAX_SUBSTEPS = 100_000
SUBSTEPS_RULE = (f"must be an integer in [1, {MAX_SUBSTEPS}] (RK4 sub-steps per 0.01 s; beyond "
                 "that they add only rounding and time)")


class _Parameter:
    """Class attribute holding one plant parameter per instance; assigning it sets ``_params_dirty``.

    Parameters
    ----------
    name : str
        The parameter's name (an attribute of the slave and a field of its ``params_type``).
    """

    __slots__ = ("name", "key")

    def __init__(self, name: str):
        self.name = name
        self.key = f"_parameter_{name}"

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        try:
            return obj.__dict__[self.key]
        except KeyError:
            raise AttributeError(f"plant parameter {self.name} is not set") from None

    def __set__(self, obj, value) -> None:
        d = obj.__dict__
        d[self.key] = value
        d["_params_dirty"] = True


class PlantSlave(ProjectSlave):
    """Base of the plant FMUs: ``x``, ``u``, ``x0``, ``substeps`` and the parameters as attributes."""

    _substeps_of: tuple = (None, None, 0)   # (h, substeps, substeps_for(h, substeps)) last used
    _xs_of = None                           # the state array whose values _xs holds (get_real)
    _xs: list = []
    _real_plans: dict | None = None         # get_real: value references -> where each value is
    # Real outputs that are elements of the state: name -> index in x (their getters read
    # float(self.x[index])); get_real reads them from one list per state. Empty: no fast path.
    state_outputs: dict[str, int] = {}

    params_type: type
    parameter_names: tuple[str, ...] = ()
    tunable_names: frozenset = frozenset()

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in cls.parameter_names:
            if not isinstance(cls.__dict__.get(name), _Parameter):
                setattr(cls, name, _Parameter(name))

    @staticmethod
    def integrate(x, u, h, p, substeps):
        raise NotImplementedError

    def initialize(self):
        self._p = self._params()
        self._params_dirty = False
        substeps = self.substeps
        if (isinstance(substeps, bool) or int(substeps) != substeps
                or not 1 <= substeps <= MAX_SUBSTEPS):
            raise ValueError(f"plant parameter substeps={substeps!r}: {SUBSTEPS_RULE}")
        self.substeps = int(substeps)
        x0 = np.array(self.x0, dtype=float)
        for i, value in enumerate(x0.tolist(), start=1):
            if not math.isfinite(value):
                raise ValueError(f"plant parameter x0[{i}]={value!r}: must be finite")
        self.x = x0
        self._cache = None

    def advance(self, t, h):
        p = self._p
        dirty = self._params_dirty
        if dirty:  # a parameter was assigned since the last step: compare them all
            changed = [n for n in self.parameter_names if getattr(self, n) != getattr(p, n)]
            if changed:
                fixed = [n for n in changed if n not in self.tunable_names]
                if fixed:
                    raise ValueError(f"plant parameter {fixed[0]}={getattr(self, fixed[0])!r}: "
                                     f"is fixed, it cannot change after initialization")
                p = self._params()
        u = float(self.u)
        if not math.isfinite(u):
            raise ValueError(f"input u={u!r} is not finite")
        sub = self._substeps_of
        if sub[0] != h or sub[1] != self.substeps:   # the same count for every step of h
            sub = self._substeps_of = (h, self.substeps, substeps_for(h, self.substeps))
        x = self.integrate(self.x, u, h, p, sub[2])
        xs = x.tolist()
        if not all(map(math.isfinite, xs)):
            raise FloatingPointError(f"the plant state became non-finite: {x!r}")
        self.x, self._p = x, p
        self._xs_of, self._xs = x, xs         # floats: tolist() of a float64 array
        if dirty:
            self._params_dirty = False

    # Fast path of get_real: a master reads the same outputs after every step, most of them the
    # state's (y = x[1], x[1..n]); their values come from one list per state array (``x`` is
    # replaced, never changed in place, by a step, an initialisation or a restore), the others
    # from their getters. Any other reference or a failure: ProjectSlave.get_real.
    def get_real(self, vrs):
        plans = self._real_plans
        if plans is None:
            plans = self._real_plans = {}
        key = tuple(vrs)
        plan = plans.get(key)
        if plan is None:
            plan = self._real_plan(key)
            if len(plans) < 16:
                plans[key] = plan
        if plan:
            try:
                x = self.x
                if x is not self._xs_of:
                    self._xs_of, self._xs = x, [float(v) for v in x.tolist()]
                xs = self._xs
                return [xs[j] if g is None else float(g()) for j, g in plan]
            except Exception:
                pass
        return super().get_real(vrs)

    def register_variable(self, var, nested: bool = True):
        super().register_variable(var, nested=nested)
        self._real_plans = None

    def _real_plan(self, vrs: tuple) -> list | None:
        """``[(state index, None) or (None, getter)]`` for the Real references ``vrs``; None if
        one is not a Real variable of this slave."""
        outputs = self.state_outputs
        if not outputs:
            return None
        getters = (self._access or self._accessors())[0]
        index = {vr: outputs[var.name] for vr, var in self.vars.items() if var.name in outputs}
        n = len(self.x)
        plan = []
        for vr in vrs:
            if vr in index and 0 <= index[vr] < n:
                plan.append((index[vr], None))
            elif vr in getters:
                plan.append((None, getters[vr]))
            else:
                return None
        return plan

    def after_restore(self):
        self._p = self._params()
        self._params_dirty = False
        self._cache = None

    def _params(self):
        values = {}
        for name in self.parameter_names:
            value = getattr(self, name)
            values[name] = float(value) if isinstance(value, (int, float)) else value
        return self.params_type(**values)
