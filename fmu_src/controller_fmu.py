"""FMI 2.0 co-simulation slave of the observer-backstepping neuro-fuzzy controller (fmu_src.core).

A thin wrapper of :class:`fmu_src.core.stack.Controller`, sampled with the period ``T`` (a fixed
parameter, 0.01 s by default) on the master's clock: the sample instants are ``t0 + j T``, ``t0`` the
start time of ``fmi2SetupExperiment`` (fmu_src.fmi.sampling). ``fmi2DoStep(t, h)`` at a sample instant
takes the input ``y`` (and ``y_ref`` when ``ref_source = "external"``) as that sample's
measurement; after the call the output ``u`` is the torque to hold from ``t`` until the next sample.
A step starting between sample instants holds ``u``. So any communication step that reaches every
sample instant works (h = T/n, or variable steps: canHandleVariableCommunicationStepSize = true),
with the results of h = T at the sample instants, bit for bit. A step that passes a sample instant
and ends between two is refused (fmi2Discard, a message naming T, h and what would work). A step
ending on a later sample instant (h = n T) is run open loop: y is taken at the communication points
only, the samples between are interpolated linearly between them (``sensor_ok`` = 0, no
identification, no stuck-sensor test) and ``u`` is held as the master holds it; one warning says
that closed-loop control needs h <= T (measured: the default loop diverges within 1.4 s at h = 2T).

The first ``commissioning_time / T`` samples are the commissioning phase (excitation,
identification); tracking starts at ``t0 + commissioning_time``, the output ``tracking_start``. The
output ``t`` is the master's time of the last sample. The default experiment starts at 0 and stops
100 s after tracking starts (``commissioning_time + 100``). The project's scenarios start at
``-commissioning_time`` (-10 s), so that time 0 is the start of tracking, as in the paper's figures
and the in-process simulator (cosim.simulate).

Variables
---------
inputs      y [rad], y_ref [rad]
outputs     u [N.m], y_d, x_hat[1..4], x_d[2..4], z[1..4], identified values f_hat[.], g_hat[.],
            sigma_hat, K_hat, y_i, sensor_ok, phase (0 commissioning, 1 tracking), t [s] (the
            master's time of the last sample), tracking_start [s];
            the union over the shipped configurations; f_hat/g_hat of a function the chosen one
            knows (not identified) read its known value, a quantity it does not have reads 0;
            before initialization every output reads the base configuration's initial state; y_i
            reads 0 once the identified model run beside has drifted away (the in-process
            simulator shows a gap). Every output is finite. An FMU built for one configuration
            (``nfbc build --config FILE.toml``,
            cosim.build.build_config_controller) carries it as ``fmu_src/configs/builtin/FILE.toml``:
            its default ``config`` is that file and its variables are sized by it alone
            (x_hat[1..m], z[1..m], x_d[2..m], f_hat/g_hat of its identified functions, its
            parameters), and its DefaultExperiment stops at its ``commissioning_time + 100``.
parameters  ``config`` (the base configuration: "default", "paper" (fmu_src.core.configs), or a TOML
            file, relative names meaning the bundled fmu_src/configs/, e.g. "dc_motor_arm.toml"), and
            every flat design parameter of the default configuration (ControllerConfig.parameters():
            ``T``, ``eta``, ``L[1]``, ``c[1]``, ``f4.prior``, ``f4.c[1,2]`` ...). Values set by the host
            before fmi2ExitInitializationMode are applied on top of the base configuration there
            (validated: an invalid value fails with a logged message naming parameter, value and
            rule). The names of ``ControllerConfig.tunable`` are tunable: a change between steps takes
            effect in the next step (an invalid value discards that step, state kept); the others
            are fixed.

Units of x_hat, z and x_d are those of the default, normal-form configuration
(zeta = y, y', y'', y'''); a built-in configuration gives units only to what it determines (y_d,
x_hat[1], z[1], and the derivatives of y when its state names are y, y', y'', ...).
"""
from __future__ import annotations

import functools
import math
import operator
from pathlib import Path

from pythonfmu.enums import Fmi2Causality, Fmi2Variability

from .core.config_file import load_config
from .core.configs import paper_config
from .core.config_file import default_config
from .core.limits import BOUNDS
from .core.stack import Controller
from .core.state import ControllerState
from .fmi.sampling import SampledSlave
from .fmi.slave import ProjectSlave, tunable

__all__ = ["NeuroFuzzyController"]

PAR = Fmi2Causality.parameter
OUT = Fmi2Causality.output
BASE_CONFIGS = {"default": default_config, "paper": paper_config}
CONFIG_DIR = Path(__file__).resolve().parent / "configs"   # bundled TOML configurations
BUILTIN_DIR = CONFIG_DIR / "builtin"   # present only in an FMU built for one configuration

_ZETA_UNITS = ("rad", "rad/s", "rad/s2", "rad/s3", "rad/s4")
_ZETA_NAMES = ("y", "y'", "y''", "y'''")

# Flat-parameter base name -> (unit, description).
_PARAMETER_TEXT = {
    "T": ("s", "sample period (the design is re-discretised for it; T <= eta and c_i T < 1)"),
    "identify": (None, "run the neuro-fuzzy identifier (Section 2)"),
    "id_data": (None, "identification data: 'filter' (state-variable filters of y, u) or 'observer'"),
    "lam": (None, "RLS forgetting factor during commissioning, per 0.01 s (lam^(T/0.01 s) per "
                  "sample)"),
    "P0": (None, "initial RLS covariance P0 = P0 I, at T = 0.01 s (scaled by T/0.01 s)"),
    "p_min": (None, "lower clip of the RLS covariance eigenvalues, at T = 0.01 s (scaled by "
                    "T/0.01 s)"),
    "p_max": (None, "upper clip of the RLS covariance eigenvalues, at T = 0.01 s (scaled by "
                    "T/0.01 s)"),
    "rls_normalize": (None, "normalised RLS (regressor divided by sqrt(1 + |phi|^2))"),
    "svf_lambda": ("1/s", "state-variable filter pole"),
    "track_adapt": (None, "what adapts while tracking: 'all', 'f', 'constants' or 'none'"),
    "track_lam": (None, "RLS forgetting factor while tracking, per 0.01 s"),
    "track_P0": (None, "RLS covariance reset value when tracking starts, at T = 0.01 s"),
    "track_p_min": (None, "lower clip of the RLS covariance eigenvalues while tracking, at "
                          "T = 0.01 s"),
    "track_p_max": (None, "upper clip of the RLS covariance eigenvalues while tracking, at "
                          "T = 0.01 s"),
    "change_P0": (None, "RLS covariance of a restart after a detected change, at T = 0.01 s"),
    "max_missing": (None, "consecutive missing samples bridged on the model, counted at "
                          "T = 0.01 s (scaled by 0.01 s/T): more is refused"),
    "id_recover": (None, "samples without identification after a sensor fault, counted at "
                         "T = 0.01 s (scaled by 0.01 s/T)"),
    "eta": ("s", "observer (12) high-gain parameter epsilon"),
    "L": (None, "observer (12) gain L_{i}"),
    "extended": (None, "extended observer state sigma_hat"),
    "observer_substeps": (None, "RK4 sub-steps of the observer per 0.01 s (at least one per "
                                "sample)"),
    "observer_model_while_commissioning": (None, "use the identified model in (12) before tracking"),
    "as_printed": (None, "accept the paper's printed (non-Hurwitz) observer gains"),
    "c": ("1/s", "backstepping gain c_{i} (15)"),
    "mu": (None, "smooth VSC width mu_{i} (15)"),
    "Gamma": (None, "adaptation gain Gamma_{i} of K_hat (15)"),
    "sigma": (None, "sigma-modification sigma_{i} of K_hat (15)"),
    "g_U": (None, "bound g_({i}-1)U of Assumption 4"),
    "K0": (None, "initial K_hat"),
    "K_min": (None, "lower bound of K_hat"),
    "K_max": (None, "upper bound of K_hat"),
    "g_min": (None, "lower bound of the identified input gain in the control law"),
    "derivative": (None, "virtual-control derivatives: 'analytic', 'difference' or 'command_filter'"),
    "cf_omega": ("rad/s", "command-filter natural frequency"),
    "cf_zeta": (None, "command-filter damping"),
    "u_max": ("N.m", "output limit |u| <= u_max"),
    "ref_source": (None, "reference: 'internal' (the paper's square wave) or 'external' (input y_ref)"),
    "ref_order": (None, "order n of the reference filter 1/(s + p)^n"),
    "ref_pole": ("1/s", "pole p of the reference filter"),
    "ref_gain": (None, "gain of the reference filter"),
    "ref_amplitude": (None, "square-wave amplitude (the paper: 10)"),
    "ref_period": ("s", "square-wave period (the paper: 20 s)"),
    "commissioning_time": ("s", "commissioning phase before tracking (excitation, then settle): "
                                "tracking starts at start time + commissioning_time"),
    "settle_time": ("s", "quiet end of the commissioning phase"),
    "excitation_rms": ("N.m", "RMS of the multisine excitation"),
    "excitation_omega_min": ("rad/s", "lowest multisine frequency"),
    "excitation_omega_max": ("rad/s", "highest multisine frequency"),
    "excitation_n": (None, "number of multisine frequencies"),
    "excitation_seed": (None, "seed of the multisine phases"),
    "bias_amplitude": ("N.m", "amplitude of the slow bias sine of the excitation"),
    "bias_period": ("s", "period of the slow bias sine"),
    "excitation_taper": ("s", "taper of the excitation's start and end"),
    "commissioning": (None, "commissioning excitation: 'adaptive' (gain probe, then scaled) or 'fixed'"),
    "y_max": ("rad", "bound of |y| while commissioning (beyond it: an error)"),
    "probe_y": ("rad", "output motion that ends the gain probe"),
    "probe_u0": ("N.m", "first torque of the gain probe"),
    "probe_doubling": ("s", "time in which the probe torque doubles"),
    "probe_u_max": ("N.m", "largest torque of the gain probe"),
    "probe_hold": ("s", "shortest hold of the probe torque"),
    "bias_angle": ("rad", "static deflection at the peak of the excitation's bias"),
    "excitation_rms_ratio": (None, "multisine RMS per N.m of measured gain"),
    "guard": (None, "fraction of y_max beyond which the excitation is scaled down"),
    "guard_factor": (None, "factor of each scale-down of the excitation"),
    "guard_interval": ("s", "shortest time between two scale-downs"),
    "guard_lookahead": ("s", "the guard also tests y + lookahead * y'"),
    "guard_recover": ("s", "time constant of the excitation scale's recovery (0: none)"),
    "du_noise": ("N.m", "RMS change of u per sample that measurement noise may cause (smoothing)"),
    "extrapolate_rules": (None, "rules commissioning did not reach take their neighbours' models"),
    "x_bound": ("rad", "bound of x_hat_1 (x_hat_i: times (2/eta)^(i-1)); beyond it an error"),
    "u_bound": ("N.m", "bound of |u| beyond which the control ran away (an error)"),
}


def _describe(name: str) -> tuple[str | None, str]:
    if "." in name:  # identified function: f4.prior, g4.lower, f4.c[1,2] ...
        fn, _, what = name.partition(".")
        text = {"prior": "prior (initial) value", "lower": "lower bound", "upper": "upper bound",
                "c": "bell centre", "a": "bell width", "b": "bell exponent"}[what.split("[")[0]]
        return None, f"identified {fn[0]}_{fn[1:]}: {text} {what.partition('[')[2].rstrip(']')}"
    base, _, index = name.partition("[")
    unit, text = _PARAMETER_TEXT.get(base, (None, f"controller design parameter {base}"))
    return unit, text.replace("{i}", index.rstrip("]")) if index else text


def base_config(name: str):
    """The configuration ``config`` names: "default", "paper", or a TOML file (absolute, or relative
    to the bundled ``fmu_src/configs/``, e.g. "dc_motor_arm.toml")."""
    if name in BASE_CONFIGS:
        return BASE_CONFIGS[name]()
    if name.endswith(".toml"):
        path = Path(name)
        path = path if path.is_absolute() else CONFIG_DIR / path
        if not path.is_file():
            raise ValueError(f"controller parameter config={name!r}: no such file {path}")
        return load_config(path)
    raise ValueError(f"controller parameter config={name!r}: must be one of {sorted(BASE_CONFIGS)} "
                     "or a .toml configuration file")


@functools.lru_cache(maxsize=None)
def _cached_config(name: str):
    return base_config(name)


@functools.lru_cache(maxsize=None)
def builtin_config() -> str | None:
    """``"builtin/<file>"`` in an FMU built for one configuration file, else None."""
    files = sorted(BUILTIN_DIR.glob("*.toml")) if BUILTIN_DIR.is_dir() else []
    if len(files) > 1:
        raise RuntimeError(f"{BUILTIN_DIR} holds {len(files)} configurations; a build puts one")
    return f"builtin/{files[0].name}" if files else None


@functools.lru_cache(maxsize=None)
def _builtin_outputs(name: str) -> tuple[str, ...]:
    ctrl = Controller(_cached_config(name))
    return tuple(ctrl.outputs(ctrl.initial_state()))


@functools.lru_cache(maxsize=None)
def _outputs_of_all_configs() -> tuple[str, ...]:
    """Output names of every configuration shipped (union; a run's absent ones read NaN)."""
    names: dict[str, None] = {}
    bundled = sorted(p.name for p in CONFIG_DIR.glob("*.toml")) if CONFIG_DIR.is_dir() else []
    for name in [*BASE_CONFIGS, *bundled]:
        ctrl = Controller(base_config(name))
        for name in ctrl.outputs(ctrl.initial_state()):
            names[name] = None
    return tuple(names)


@functools.lru_cache(maxsize=16)
def _initial_outputs(name: str, names: tuple[str, ...]) -> tuple[float, ...]:
    """The outputs ``names`` of configuration ``name``'s initial state (read before
    initialization)."""
    ctrl = Controller(_cached_config(name))
    return tuple(ctrl.output_reader(names)(ctrl.initial_state()))


class NeuroFuzzyController(SampledSlave, ProjectSlave):
    """The controller stack as an FMI 2.0 co-simulation slave (see the module docstring)."""

    description = ("Observer backstepping neuro-fuzzy controller: ANFIS identifier with RLS, "
                   "high-gain observer (12), backstepping with smooth VSC; one sample per step")
    author = "nfbc project"
    version = "0.1.0"
    model_options = {"canHandleVariableCommunicationStepSize": True}
    state_attributes = ("params", "host_set", "base", "y", "y_ref", "start_time", "point",
                        "clock_pos")

    def __init__(self, **kwargs):
        builtin = builtin_config()
        cfg = default_config() if builtin is None else _cached_config(builtin)
        self.default_experiment_values = (0.0, cfg.commissioning_time + 100.0, cfg.T)
        super().__init__(**kwargs)
        self.start_time = 0.0             # the master's start time (fmi2SetupExperiment)
        self._reset_clock()               # point (t, y, y_ref) of the last step, clock_pos
        self.base = builtin or "default"
        self._builtin = builtin
        self.params: dict[str, float | int | bool | str] = dict(cfg.parameters())
        self.host_set: list[str] = []   # parameters the host set: applied on top of the base
        self.y = 0.0
        self.y_ref = 0.0
        self._tunable = cfg.tunable
        self._cfg = cfg
        self._ctrl: Controller | None = None
        self._applied: dict | None = None
        self._configured_base: str | None = None
        self.state: ControllerState | None = None
        self._read = None                 # the controller's output reader (of _out_names)
        self._flat_of, self._flat_k, self._flat = None, -1, []   # outputs of one state, cached
        self._out_names: list[str] = []   # Real outputs in registration order
        self._picks: dict = {}            # get_real: value references -> their gather
        self._params_changed = False      # set by a parameter's setter, cleared once applied

        self.real("y", causality=Fmi2Causality.input, unit="rad",
                  description="measurement y = x1, sampled at the start of each step")
        self.real("y_ref", causality=Fmi2Causality.input, unit="rad",
                  description="external reference (used when ref_source = 'external')")
        for name in (_outputs_of_all_configs() if builtin is None else _builtin_outputs(builtin)):
            self._register_output(name)
        self._out_names.append("tracking_start")
        self.real("tracking_start", causality=OUT, variability=Fmi2Variability.discrete, unit="s",
                  description="the master's time at which tracking starts: start time + "
                              "commissioning_time", getter=lambda: self._output("tracking_start"),
                  initial_depends=["commissioning_time"])
        self.string("config", causality=PAR, variability=Fmi2Variability.fixed, attr="base",
                    description="base configuration the parameters apply to: 'default', 'paper', or "
                                "a .toml file (relative names: the bundled fmu_src/configs/)"
                                + ("" if builtin is None else
                                   f"; default {builtin}, the configuration built in "
                                   f"('{cfg.name}', m = {cfg.structure.m})"))
        for name, value in self.params.items():
            self._register_parameter(name, value)
        by_name = {v.name: vr for vr, v in self.vars.items()}
        self._out_slot = {by_name[name]: i for i, name in enumerate(self._out_names)}
        self._out_index = {name: i for i, name in enumerate(self._out_names)}
        # the outputs _outputs_now sets itself: y_i (finite), tracking_start, t (master's time)
        self._fixed_slots = (self._out_index.get("y_i"), self._out_index["tracking_start"],
                             self._out_index.get("t"))
        self._vr_u = by_name["u"]

    # -- registration ------------------------------------------------------------------------
    def _register_output(self, name: str):
        base, _, index = name.partition("[")
        i = int(index.rstrip("]")) if index else None
        if self._builtin is not None:
            self._register_builtin_output(name, base, i)
            return
        unit, text = {
            "u": ("N.m", "control torque, held over the step just taken"),
            "y_d": ("rad", "desired output y_d (reference filter output)"),
            "t": ("s", "the master's time of the last sample"),
            "y_i": ("rad", "output of the identified system (4) run in parallel, driven by u"),
            "sigma_hat": ("rad/s4", "extended observer state sigma_hat (lumped model error)"),
            "K_hat": (None, "sum of |K_hat|, the adaptive VSC bounds"),
            "x_hat": (_ZETA_UNITS[(i or 1) - 1], f"observer estimate x_hat_{i} "
                                                  f"(default configuration: {_ZETA_NAMES[(i or 1) - 1]})"),
            "z": (_ZETA_UNITS[(i or 1) - 1], f"backstepping error z_{i} = x_hat_{i} - x_{i}d"),
            "x_d": (_ZETA_UNITS[(i or 1) - 1], f"virtual control x_{i}d"),
            "f_hat": ("rad/s4" if i == 4 else None, f"identified f_{i} at the last sample"),
            "g_hat": ("rad/(N.m.s4)" if i == 4 else None, f"identified g_{i} at the last sample"),
        }.get(base, (None, f"controller output {name}"))
        if base == "phase":
            self.integer(name, causality=OUT, variability=Fmi2Variability.discrete,
                         description="phase: 0 commissioning, 1 tracking",
                         getter=self._phase, initial_depends=[])
            return
        self._out_names.append(name)
        self.real(name, causality=OUT, variability=Fmi2Variability.discrete, unit=unit,
                  description=text, getter=lambda: self._output(name), initial_depends=[])

    def _register_builtin_output(self, name: str, base: str, i: int | None):
        """Outputs of an FMU built for one configuration: units only where it determines them."""
        s = self._cfg.structure
        names = tuple(s.names) if s.names else tuple(f"x{j}" for j in range(1, s.m + 1))
        normal = names == tuple("y" + "'" * j for j in range(len(names)))
        zeta = _ZETA_UNITS[i - 1] if i and (normal or i == 1) and i <= len(_ZETA_UNITS) else None
        state = names[i - 1] if i and i <= len(names) else ""
        unit, text = {
            "u": (None, "control in the plant's input unit, held over the step just taken"),
            "y_d": ("rad", "desired output y_d (reference filter output)"),
            "t": ("s", "the master's time of the last sample"),
            "y_i": ("rad", "output of the identified system (4) run in parallel, driven by u"),
            "sigma_hat": (None, "extended observer state sigma_hat (lumped model error)"),
            "K_hat": (None, "sum of |K_hat|, the adaptive VSC bounds"),
            "x_hat": (zeta, f"observer estimate x_hat_{i} ({state})"),
            "z": (zeta, f"backstepping error z_{i} = x_hat_{i} - x_{i}d"),
            "x_d": (zeta, f"virtual control x_{i}d"),
            "f_hat": (None, f"identified f_{i} at the last sample"),
            "g_hat": (None, f"identified g_{i} at the last sample"),
        }.get(base, (None, f"controller output {name}"))
        if base == "phase":
            self.integer(name, causality=OUT, variability=Fmi2Variability.discrete,
                         description="phase: 0 commissioning, 1 tracking",
                         getter=self._phase, initial_depends=[])
            return
        self._out_names.append(name)
        self.real(name, causality=OUT, variability=Fmi2Variability.discrete, unit=unit,
                  description=text, getter=lambda: self._output(name), initial_depends=[])

    def _output(self, name: str) -> float:
        """An output's value, read from the controller state (Controller.output_reader: known
        functions give their values, quantities the configuration does not have 0.0). Before
        initialization: the values of the base configuration's initial state (u = 0)."""
        values = self._outputs_now()
        if values is None:
            if name == "tracking_start":
                return self.tracking_start()
            if name == "t":                       # no sample yet
                return self.start_time - self._cfg.T
            try:
                values = _initial_outputs(self.base, tuple(self._out_names))
            except Exception:  # noqa: BLE001 - an invalid config is reported at initialization
                return 0.0
        return values[self._out_index[name]]

    def _outputs_now(self) -> list | None:
        """Every Real output of the current state (computed once per state and sample)."""
        st = self.state
        if st is None or self._read is None:
            return None
        if st is not self._flat_of or st.k != self._flat_k:
            flat = self._read(st)
            i_yi, i_start, i_t = self._fixed_slots
            if i_yi is not None and not math.isfinite(flat[i_yi]):
                flat[i_yi] = 0.0          # the identified model drifted away (core: NaN, a gap)
            flat[i_start] = self.start_time + self._cfg.commissioning_time   # tracking_start()
            if i_t is not None:   # the master's time of the last sample (the core's: tracking)
                flat[i_t] = self.start_time + (st.k - 1) * self._cfg.T
            self._flat, self._flat_of, self._flat_k = flat, st, st.k
        return self._flat

    def tracking_start(self) -> float:
        """The master's time at which tracking starts (start time + commissioning_time)."""
        return self.start_time + self._cfg.commissioning_time

    def _use(self, ctrl) -> None:
        self._read = ctrl.output_reader(self._out_names)
        self._flat_of = None
        self._calls = self._calls_of(ctrl)

    @staticmethod
    def _calls_of(ctrl):
        """The step and bridge functions :meth:`SampledSlave._take_samples` calls (built once
        per controller, not per step)."""
        return (lambda s, y, r, gap: ctrl.step(s, y, r, after_gap=gap),
                lambda s, y, r: ctrl.bridge(s, y, r, identify=False))

    def get_real(self, vrs):
        st = self.state
        if (len(vrs) == 1 and vrs[0] == self._vr_u and st is not None and self._read is not None
                and st is not self._flat_of):
            return [st.u]                     # the control alone: no need to gather the others
        values = self._outputs_now()
        if values is not None:
            # outputs from the gathered list, any other Real (parameters, inputs: libcosim reads
            # every variable after every step) from its getter; on any failure the general path
            # gives pythonfmu's result or error. A master reads the same outputs at every step:
            # the gather of each list of output references asked for is made once (a few kept).
            key = tuple(vrs)
            pick = self._picks.get(key)
            if pick is not None:
                return pick(values)
            slot = self._out_slot
            try:
                index = [slot[vr] for vr in vrs]
            except KeyError:
                pass
            else:
                if len(self._picks) < 16 and len(index) > 1:
                    gather = operator.itemgetter(*index)
                    self._picks[key] = pick = lambda flat: list(gather(flat))
                    return pick(values)
                return [values[i] for i in index]
            try:
                getters = (self._access or self._accessors())[0]
                return [values[slot[vr]] if vr in slot else float(getters[vr]()) for vr in vrs]
            except Exception:
                pass
        return super().get_real(vrs)

    def _phase(self) -> int:
        return 0 if self.state is None else int(self.state.phase)

    def _register_parameter(self, name: str, value):
        unit, text = _describe(name)
        variability = tunable(name in self._tunable)

        def getter():
            return self.params[name]

        def setter(v):
            self.params[name] = v
            self._params_changed = True
            if name not in self.host_set:
                self.host_set.append(name)

        kw = dict(causality=PAR, variability=variability, description=text, getter=getter,
                  setter=setter)
        if isinstance(value, bool):
            self.boolean(name, **kw)
        elif isinstance(value, int):
            bound = BOUNDS[name]     # every Integer parameter has its range (in the description)
            self.integer(name, min=bound.lo, max=bound.hi, **kw)
        elif isinstance(value, str):
            self.string(name, **kw)
        else:
            self.real(name, unit=unit, **kw)

    # -- ProjectSlave hooks ------------------------------------------------------------------
    def _configure(self):
        """Validated configuration and controller for the current parameter values."""
        chosen = {name: self.params[name] for name in self.host_set}
        cfg = base_config(self.base).with_parameters(chosen)
        self._configured_base = self.base
        return cfg, Controller(cfg), chosen

    def initialize(self):
        self._cfg, self._ctrl, self._applied = self._configure()
        self.state = self._ctrl.initial_state()
        self._reset_clock()
        self._use(self._ctrl)
        self._params_changed = False

    def advance(self, t, h):
        ctrl, cfg = self._ctrl, self._cfg
        plan = self._plan(cfg.T, t, h, self.state.k)
        if self.base != self._configured_base:
            raise ValueError(f"controller parameter config={self.base!r}: is fixed, it cannot "
                             "change after initialization")
        chosen = self._applied
        if self._params_changed:
            chosen = {name: self.params[name] for name in self.host_set}
        if chosen is not self._applied and chosen != self._applied:
            current = cfg.parameters()
            changed = [n for n in chosen if current.get(n) != chosen[n]]
            fixed = [n for n in changed if n not in cfg.tunable]
            if fixed:
                raise ValueError(f"controller parameter {fixed[0]}={chosen[fixed[0]]!r}: is fixed, "
                                 "it cannot change after initialization")
            cfg, ctrl, chosen = self._configure()
        y = float(self.y)
        y_ref = float(self.y_ref) if cfg.ref_source == "external" else None
        step, bridge = self._calls if ctrl is self._ctrl else self._calls_of(ctrl)
        self.state = self._take_samples(plan, self.state, t, y, y_ref, step=step, bridge=bridge,
                                        copy=ControllerState.copy)
        self._warn_coarse(plan, h, cfg.T)
        if ctrl is not self._ctrl:
            self._use(ctrl)
        self._cfg, self._ctrl, self._applied = cfg, ctrl, chosen
        self._params_changed = False

    def capture_state(self):
        state = super().capture_state()
        state["controller"] = None if self.state is None else self.state.copy()
        return state

    def restore_state(self, state):
        super().restore_state(state)
        ctrl_state = state["controller"]
        self.state = None if ctrl_state is None else ctrl_state.copy()

    def after_restore(self):
        if not self._initialized:
            self._ctrl = None
            self._read = None
            return
        chosen = {name: self.params[name] for name in self.host_set}
        if self._ctrl is None or chosen != self._applied or self._configured_base != self.base:
            self._cfg, self._ctrl, self._applied = self._configure()
        self._use(self._ctrl)
        self._params_changed = False

    @classmethod
    def state_to_plain(cls, state):
        plain = dict(state)
        if plain["controller"] is not None:
            plain["controller"] = plain["controller"].to_bytes()
        return plain

    @classmethod
    def state_from_plain(cls, plain):
        state = dict(plain)
        if state["controller"] is not None:
            state["controller"] = ControllerState.from_bytes(state["controller"])
        return state
