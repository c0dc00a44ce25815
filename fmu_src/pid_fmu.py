"""FMI 2.0 co-simulation slave of the PID baseline (:mod:`fmu_src.core.pid`), with the interface of
the adaptive controller FMU: input ``y`` (and ``y_ref``), output ``u``, sampled with the period
``T`` on the master's clock as the adaptive controller is (fmu_src.fmi.sampling: any communication
step reaching every sample instant, h = T/n or variable steps, gives the samples of h = T; a step
of n T runs open loop with y interpolated between the communication points and u held, and one
warning).

It tracks the reference of a controller configuration (parameter ``config``, as the adaptive
controller's: "default" = fmu_src/configs/flexible_joint.toml, or a bundled/absolute .toml file) and
counts samples the same way: the first ``commissioning_time / T`` samples precede tracking (the PID
regulates ``y`` to 0 meanwhile), which starts at the output ``tracking_start`` = start time +
``commissioning_time``; so a scenario written for the adaptive controller runs unchanged with this
FMU.

Variables
---------
inputs      y [rad], y_ref [rad] (used when ref_source = "external")
outputs     u [N.m] (the plant's input unit: V for the DC-motor arm), y_d [rad], e = y_d - y [rad],
            P, I, D, u_ff (the terms of u), phase (0 before tracking, 1 tracking), t [s] (the
            master's time of the last sample), tracking_start [s]
parameters  ``config``; the gains ``Kp, Ki, Kd, Tf, Tt, u_max, ff[1..4]`` (tunable; their start
            values are the tuned gains of the default configuration, fmu_src.core.pid.TUNED); the
            reference and time base of the configuration: ``T, ref_source, ref_order, ref_pole,
            ref_gain, ref_amplitude, ref_period, commissioning_time`` (fixed).
            Values the host sets before fmi2ExitInitializationMode apply on top of the chosen
            configuration and its tuned gains; invalid values fail there with a logged message.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pythonfmu.enums import Fmi2Causality, Fmi2Variability

from .controller_fmu import base_config
from .core.config_file import default_config
from .core.limits import BOUNDS
from .core.pid import TUNED, PidGains, PidState
from .core.pid import PidController as PidCore
from .fmi.sampling import SampledSlave
from .fmi.slave import ProjectSlave, tunable

__all__ = ["PidController"]

PAR = Fmi2Causality.parameter
OUT = Fmi2Causality.output

_GAIN_TEXT = {
    "Kp": (None, "proportional gain [u/rad]"),
    "Ki": (None, "integral gain [u/(rad.s)]"),
    "Kd": (None, "derivative gain [u.s/rad]"),
    "Tf": ("s", "derivative filter time constant"),
    "Tt": ("s", "anti-windup (back-calculation) tracking time constant; inf: none"),
    "u_max": (None, "output limit |u| <= u_max [u]; inf: none"),
    "ff[1]": (None, "feed-forward gain of y_d [u/rad]"),
    "ff[2]": (None, "feed-forward gain of y_d' [u.s/rad]"),
    "ff[3]": (None, "feed-forward gain of y_d'' [u.s2/rad]"),
    "ff[4]": (None, "feed-forward gain of y_d''' [u.s3/rad]"),
}
_REFERENCE_TEXT = {
    "T": ("s", "sample period"),
    "ref_source": (None, "reference: 'internal' (square wave) or 'external' (input y_ref)"),
    "ref_order": (None, "order n of the reference filter 1/(s + p)^n"),
    "ref_pole": ("1/s", "pole p of the reference filter"),
    "ref_gain": (None, "gain of the reference filter"),
    "ref_amplitude": (None, "square-wave amplitude"),
    "ref_period": ("s", "square-wave period"),
    "commissioning_time": ("s", "time before tracking starts (the PID regulates to 0 meanwhile)"),
}
_OUTPUTS = {
    "u": ("N.m", "control, held over the step just taken (plant input unit: V for the DC-motor "
                 "arm)"),
    "y_d": ("rad", "desired output y_d (the adaptive controller's reference generator)"),
    "e": ("rad", "tracking error y_d - y at the last sample"),
    "P": ("N.m", "proportional term of u"),
    "I": ("N.m", "integrator (for the next sample)"),
    "D": ("N.m", "filtered derivative term of u"),
    "u_ff": ("N.m", "feed-forward term of u"),
    "t": ("s", "the master's time of the last sample"),
    "tracking_start": ("s", "the master's time at which tracking starts: start time + "
                            "commissioning_time"),
}


def _gains_dict(g: PidGains) -> dict[str, float]:
    out = {"Kp": g.Kp, "Ki": g.Ki, "Kd": g.Kd, "Tf": g.Tf, "Tt": g.Tt, "u_max": g.u_max}
    out.update({f"ff[{i}]": float(v) for i, v in enumerate(g.ff, 1)})
    return out


def _gains(values: dict[str, float]) -> PidGains:
    return PidGains(**{k: float(values[k]) for k in ("Kp", "Ki", "Kd", "Tf", "Tt", "u_max")},
                    ff=tuple(float(values[f"ff[{i}]"]) for i in range(1, 5)))


class PidController(SampledSlave, ProjectSlave):
    """The PID baseline as an FMI 2.0 co-simulation slave (see the module docstring)."""

    description = ("PID baseline on y (derivative filter, back-calculation anti-windup, optional "
                   "reference feed-forward), tracking the adaptive controller's reference")
    author = "nfbc project"
    version = "0.1.0"
    model_options = {"canHandleVariableCommunicationStepSize": True}
    state_attributes = ("params", "host_set", "base", "y", "y_ref", "out", "start_time",
                        "point", "clock_pos")

    def __init__(self, **kwargs):
        cfg = default_config()
        self.default_experiment_values = (0.0, cfg.commissioning_time + 100.0, cfg.T)
        super().__init__(**kwargs)
        self.start_time = 0.0
        self._reset_clock()
        self.base = "default"
        ref = cfg.parameters()
        self.params: dict[str, float | int | str] = {
            **_gains_dict(TUNED[cfg.name]), **{n: ref[n] for n in _REFERENCE_TEXT}}
        self.host_set: list[str] = []
        self.y = 0.0
        self.y_ref = 0.0
        self._ctrl: PidCore | None = None
        self._applied: dict | None = None
        self._effective: dict = {}
        self.pid: PidState | None = None
        self.out: dict[str, float] = {}

        self.real("y", causality=Fmi2Causality.input, unit="rad",
                  description="measurement y, sampled at the start of each step")
        self.real("y_ref", causality=Fmi2Causality.input, unit="rad",
                  description="external reference (used when ref_source = 'external')")
        for name, (unit, text) in _OUTPUTS.items():
            self.real(name, causality=OUT, variability=Fmi2Variability.discrete, unit=unit,
                      description=text, getter=lambda name=name: float(self.out.get(name, 0.0)),
                      initial_depends=["commissioning_time"] if name == "tracking_start" else [])
        self.integer("phase", causality=OUT, variability=Fmi2Variability.discrete,
                     description="phase: 0 before tracking, 1 tracking",
                     getter=lambda: int(self.out.get("phase", 0)), initial_depends=[])
        self.string("config", causality=PAR, variability=Fmi2Variability.fixed, attr="base",
                    description="controller configuration whose reference (and tuned gains, "
                                "fmu_src.core.pid.TUNED) the PID uses: 'default' or a .toml file")
        for name, (unit, text) in {**_GAIN_TEXT, **_REFERENCE_TEXT}.items():
            self._register_parameter(name, unit, text, tunable(name in _GAIN_TEXT))

    def _register_parameter(self, name, unit, text, variability):
        value = self.params[name]

        def getter():
            return self.params[name]

        def setter(v):
            self.params[name] = v
            if name not in self.host_set:
                self.host_set.append(name)

        kw = dict(causality=PAR, variability=variability, description=text, getter=getter,
                  setter=setter)
        if isinstance(value, str):
            self.string(name, **kw)
        elif isinstance(value, int) and not isinstance(value, bool):
            bound = BOUNDS[name]     # every Integer parameter has its range (in the description)
            self.integer(name, min=bound.lo, max=bound.hi, **kw)
        else:
            self.real(name, unit=unit, **kw)

    # -- ProjectSlave hooks ------------------------------------------------------------------
    def _configure(self) -> tuple[PidCore, dict, dict]:
        chosen = {name: self.params[name] for name in self.host_set}
        base = base_config(self.base)
        reference = {n: v for n, v in chosen.items() if n in _REFERENCE_TEXT}
        if "commissioning_time" in reference:  # the PID has no settle phase: keep it consistent
            reference["settle_time"] = min(base.settle_time, float(reference["commissioning_time"]))
        cfg = base.with_parameters(reference)
        gains = {n: v for n, v in chosen.items() if n in _GAIN_TEXT}
        if cfg.name in TUNED:
            values = {**_gains_dict(TUNED[cfg.name]), **gains}
        else:
            missing = [n for n in ("Kp", "Ki", "Kd", "Tf", "Tt") if n not in gains]
            if missing:
                raise ValueError(f"PID: no tuned gains for configuration {cfg.name!r} (tuned: "
                                 f"{', '.join(sorted(TUNED))}); set {', '.join(missing)}")
            values = {"u_max": math.inf, **{f"ff[{i}]": 0.0 for i in range(1, 5)}, **gains}
        ref = cfg.parameters()
        effective = {**values, **{n: ref[n] for n in _REFERENCE_TEXT}}
        return PidCore.from_config(cfg, _gains(values)), chosen, effective

    def initialize(self):
        self._ctrl, self._applied, self._effective = self._configure()
        self.pid = self._ctrl.initial_state()
        self._reset_clock()
        self.out = {"u": 0.0, "phase": float(self.pid.phase),
                    "tracking_start": self._tracking_start(self._effective)}

    def _tracking_start(self, effective: dict) -> float:
        return self.start_time + float(effective["commissioning_time"])

    def advance(self, t, h):
        ctrl = self._ctrl
        plan = self._plan(ctrl.T, t, h, self.pid.k)
        chosen = {name: self.params[name] for name in self.host_set}
        effective = self._effective
        if chosen != self._applied:
            fixed = [n for n in chosen if n in _REFERENCE_TEXT and chosen[n] != effective[n]]
            if fixed:
                raise ValueError(f"PID parameter {fixed[0]}={chosen[fixed[0]]!r}: is fixed, it "
                                 "cannot change after initialization")
            ctrl, chosen, effective = self._configure()
        work = self._take_samples(
            plan, self.pid.copy(), t, float(self.y), float(self.y_ref) if ctrl.external else None,
            step=lambda s, y, r, gap: ctrl.step(s, y, r), bridge=ctrl.bridge, copy=PidState.copy)
        self._warn_coarse(plan, h, ctrl.T)
        self._ctrl, self._applied, self._effective, self.pid = ctrl, chosen, effective, work
        out = ctrl.outputs(work)
        start = self._tracking_start(effective)
        out["t"] = self.start_time + (work.k - 1) * ctrl.T   # the master's time of that sample
        out["tracking_start"] = start
        self.out = out

    def capture_state(self):
        state = super().capture_state()
        state["pid"] = None if self.pid is None else self.pid.copy()
        return state

    def restore_state(self, state):
        super().restore_state(state)
        self.pid = None if state["pid"] is None else state["pid"].copy()

    def after_restore(self):
        if not self._initialized:
            self._ctrl = None
            return
        self._ctrl, self._applied, self._effective = self._configure()

    @classmethod
    def state_to_plain(cls, state):
        plain = dict(state)
        if plain["pid"] is not None:
            plain["pid"] = dataclasses.asdict(plain["pid"])
        return plain

    @classmethod
    def state_from_plain(cls, plain):
        state = dict(plain)
        if state["pid"] is not None:
            d = dict(state["pid"])
            d["wr"], d["yd"] = np.asarray(d["wr"], dtype=float), np.asarray(d["yd"], dtype=float)
            state["pid"] = PidState(**d)
        return state
