"""The slave base of the project's pythonfmu 0.7.0 co-simulation slaves and its lifecycle.

A slave derives from :class:`ProjectSlave`, registers its variables with :meth:`ProjectSlave.real`,
:meth:`ProjectSlave.real_array`, :meth:`ProjectSlave.integer`, ... (units, descriptions and
ModelStructure dependencies included) and implements two hooks:

``initialize()``
    called by ``fmi2ExitInitializationMode``: validate the parameters (whose start values arrive after
    ``__init__``), rebuild derived quantities, set the initial state.
``advance(t, h)``
    called by ``fmi2DoStep``: advance from ``t`` to ``t + h``; must leave the state untouched when it
    raises (compute first, commit last).

and lists its state in ``state_attributes``. Everything else is here:

* ``to_xml()`` writes a modelDescription that passes ``fmpy.validation.validate_fmu`` and
  ``fmutool -check``: UnitDefinitions, per-variable unit/description/min/max, DefaultExperiment
  (0 .. 100 s, step 0.01 s), ModelStructure with Outputs and InitialUnknowns and their dependencies,
  ``canGetAndSetFMUstate`` and ``canSerializeFMUstate``.
* complete FMU state: ``fmi2GetFMUstate`` captures deep copies of ``state_attributes`` (numpy arrays
  included), ``fmi2SetFMUstate`` restores copies, and the serialised form round-trips bit-identically
  (a slave holding objects that are not plain data converts them in ``state_to_plain`` and
  ``state_from_plain``, e.g. the controller's ``ControllerState.to_bytes``).
* errors never escape to the host as a crash (see below).

The entry module that ``cosim/build.py`` writes into each FMU handles what concerns loading: unique
module names, private copies of the bundled packages, and a reference pythonfmu 0.7.0's binary drops
on every ``fmi2Instantiate`` (docs/fmu-hosting.md).

What the FMU's binary does with the slave's results
---------------------------------------------------
The linux64 binary is the project's (``fmu_src/fmi2_python.c``; it passes ``fmi_binary="nfbc"``),
the win64 one pythonfmu 0.7.0's:

* ``do_step`` returning ``False`` is reported as ``fmi2Discard`` (and fmi2Terminated becomes true).
* An exception escaping a callback: ``fmi2Error`` with its message, the instance then in the error
  state (the project's binary); ``fmi2Fatal`` (pythonfmu's, which then releases the slave class,
  the instance and its log queue, and releases them *again* in ``fmi2FreeInstance``: under that
  binary only, before an exception leaves this module, the slave takes one extra reference to each
  of the three (:func:`_absorb_double_release`), so that freeing the instance after the fatal status
  cannot free live objects; the instance leaks instead of crashing the host).
* Messages queued by ``log()`` of status warning and above always reach the host's logger (the
  project's binary); the others, and under pythonfmu's binary all of them, only with
  ``loggingOn = fmi2True`` (or after ``fmi2SetDebugLogging``).

Hence: a failing ``advance`` (non-finite input, invalid tunable parameter, integration failure) is
logged with status error and returns ``fmi2Discard``, state unchanged; a failing ``initialize``
(invalid parameters) is logged and raises out of ``fmi2ExitInitializationMode``, which FMPy raises
as ``FMICallException``; so do errors in get/set of values or states (an unknown value reference is
logged as such).

Calls out of order (FMI 2.0 section 4.2.4) are refused by the project's binary before the slave
sees them (fmi2Error, nothing changed). For pythonfmu's binary the slave checks them itself:
``fmi2DoStep`` before ``fmi2ExitInitializationMode`` or after ``fmi2Terminate`` returns
``fmi2Discard`` with a logged message; ``fmi2EnterInitializationMode`` or
``fmi2ExitInitializationMode`` once initialised or terminated (without ``fmi2Reset``, which
re-creates the slave) raises, instead of silently re-initialising the state.

The serialised state is :mod:`fmu_src.fmi.state_codec`'s (a pickle restricted to built-in types);
the modelDescription is completed by :mod:`fmu_src.fmi.model_description`.
"""
from __future__ import annotations

import copy
import ctypes
import functools
import math
from typing import Any, Callable, ClassVar, Sequence
from xml.etree.ElementTree import Element

from pythonfmu import Fmi2Slave
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Causality, Fmi2Status, Fmi2Variability
from pythonfmu.variables import Boolean, Integer, Real, String

from .model_description import VarInfo, complete
from .state_codec import decode_state, encode_state
from .units import UNITS

__all__ = ["ProjectSlave", "FmuError", "tunable"]


class FmuError(RuntimeError):
    """Raised out of a slave callback after logging (reported to the host as fmi2Error; as
    fmi2Fatal by pythonfmu's binary)."""


def _absorb_double_release(slave: Fmi2Slave) -> None:
    """Take one extra reference to what pythonfmu 0.7.0 releases twice after an exception.

    Its C++ ``handle_py_exception`` releases the class, the instance and the log queue, and
    ``fmi2FreeInstance`` releases them again. Without these references a host that frees the instance
    after fmi2Fatal would free live objects (use after free). The cost is one leaked instance per fatal
    error. ``ctypes.pythonapi`` resolves to the interpreter that is running this code.

    Still needed: every FMU ships pythonfmu 0.7.0's win64 binary (and a linux64 build with
    ``NFBC_FMI_BINARY=pythonfmu`` uses its binary); the project's binary releases each object once
    and is never given this (``_pythonfmu_binary`` is false under it).
    """
    try:
        incref = ctypes.pythonapi.Py_IncRef
        incref.argtypes = [ctypes.py_object]
        incref.restype = None
        for obj in (type(slave), slave, slave.log_queue):
            incref(obj)
    except Exception:  # never let the safety net itself raise
        pass


class ProjectSlave(Fmi2Slave):
    """Base of the project's FMI 2.0 co-simulation slaves (abstract: see the module docstring).

    Class attributes a subclass sets
    --------------------------------
    state_attributes : tuple of str
        Instance attributes that make up the FMU state (everything ``advance`` reads or writes,
        tunable parameters included). Each must hold plain data or numpy arrays; a subclass holding
        other objects overrides :meth:`capture_state` / :meth:`restore_state`.
    default_experiment_values : (start, stop, step)
    model_options : dict
        CoSimulation flags overriding pythonfmu's defaults (e.g. canHandleVariableCommunicationStepSize);
        canGetAndSetFMUstate and canSerializeFMUstate are always true.
    """

    state_attributes: ClassVar[tuple[str, ...]] = ()
    default_experiment_values: ClassVar[tuple[float, float, float]] = (0.0, 100.0, 0.01)
    extra_units: ClassVar[dict[str, dict[str, int]]] = {}
    # CoSimulation capability flags written into the modelDescription (FMI 2.0 section 4.3.1).
    model_options: ClassVar[dict[str, bool]] = {}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        # The project's FMI binary (fmu_src/fmi2_python.c, linux64) passes fmi_binary="nfbc";
        # pythonfmu 0.7.0's binary (win64, or a build with NFBC_FMI_BINARY=pythonfmu) does not.
        self._pythonfmu_binary = kwargs.get("fmi_binary") != "nfbc"
        start, stop, step = self.default_experiment_values
        self.default_experiment = DefaultExperiment(start_time=start, stop_time=stop, step_size=step)
        self._info: dict[str, VarInfo] = {}
        self._access: tuple[dict, dict, dict] | None = None  # see _accessors
        self._initialized = False
        self._failure: str | None = None
        self._terminated = False  # after fmi2Terminate only get, state, reset and free are allowed
        self.time = 0.0

    # -- hooks -------------------------------------------------------------------------------
    def initialize(self) -> None:  # pragma: no cover - overridden
        """Validate parameters, rebuild derived quantities and set the initial state."""
        raise NotImplementedError

    def advance(self, t: float, h: float) -> None:  # pragma: no cover - overridden
        """Advance from t to t + h; leave the state unchanged when raising."""
        raise NotImplementedError

    def after_restore(self) -> None:
        """Rebuild derived quantities after an FMU state was restored (default: nothing)."""

    def capture_state(self) -> dict[str, Any]:
        """Deep copy of the state (plain data and numpy arrays only)."""
        state = {name: copy.deepcopy(getattr(self, name)) for name in self.state_attributes}
        state["time"] = self.time
        state["_initialized"] = self._initialized
        state["_failure"] = self._failure
        return state

    def restore_state(self, state: dict[str, Any]) -> None:
        for name in self.state_attributes:
            setattr(self, name, copy.deepcopy(state[name]))
        self.time = state["time"]
        self._initialized = state["_initialized"]
        self._failure = state["_failure"]
        self.after_restore()

    # -- variable registration ---------------------------------------------------------------
    def _add(self, cls, name, *, causality, variability=None, initial=None, description,
             unit=None, min=None, max=None, nominal=None, getter=None, setter=None, attr=None,
             depends=None, initial_depends=None):
        """Register one scalar variable.

        depends : sequence of str, outputs only
            Inputs the output depends on directly within a communication point (FMI 2.0
            ModelStructure/Outputs); ``()`` (default) means no direct feedthrough.
        initial_depends : sequence of str or None, outputs only
            Knowns (parameters, inputs with initial exact) the output's initial value depends on;
            None writes no list, which FMI reads as "depends on all knowns".
        """
        if causality not in (Fmi2Causality.parameter, Fmi2Causality.output, Fmi2Causality.input,
                             Fmi2Causality.local, Fmi2Causality.calculatedParameter):
            raise ValueError(f"variable {name}: unsupported causality {causality}")
        if unit is not None and unit not in UNITS and unit not in self.extra_units:
            raise ValueError(f"variable {name}: unit {unit!r} is not defined in fmu_src.fmi.units.UNITS")
        attr = attr or name
        if getter is None:  # partials of the built-ins: no Python frame per call
            getter = functools.partial(getattr, self, attr)
        if setter is None and causality in (Fmi2Causality.parameter, Fmi2Causality.input):
            setter = functools.partial(setattr, self, attr)
        if setter is None:
            setter = self._read_only(name)
        var = cls(name, causality=causality, variability=variability, initial=initial,
                  description=description, getter=getter, setter=setter)
        self.register_variable(var, nested=False)
        is_output = causality == Fmi2Causality.output
        self._info[name] = VarInfo(
            unit=unit, min=min, max=max, nominal=nominal,
            output_depends=tuple(depends or ()) if is_output else None,
            initial_depends=(tuple(initial_depends) if initial_depends is not None else None),
        )
        return var

    def register_variable(self, var, nested: bool = True):
        super().register_variable(var, nested=nested)
        self._access = None  # rebuilt by the next get/set fast path

    def _accessors(self) -> tuple[dict, dict, dict]:
        """``({vr: getter}, {vr: setter})`` of the Real variables and ``{vr: getter}`` of the
        Integer ones, for the get/set fast paths."""
        reals = [(vr, var) for vr, var in self.vars.items() if isinstance(var, Real)]
        self._access = ({vr: var.getter for vr, var in reals},
                        {vr: var.setter for vr, var in reals if var.setter is not None},
                        {vr: var.getter for vr, var in self.vars.items() if isinstance(var, Integer)})
        return self._access

    def _read_only(self, name):
        def refuse(value):
            raise FmuError(f"variable {name} cannot be set (it is not an input or a parameter)")
        return refuse

    def real(self, name, **kw):
        """Register a Real; see :meth:`_add` for the keywords."""
        return self._add(Real, name, **kw)

    def integer(self, name, **kw):
        return self._add(Integer, name, **kw)

    def boolean(self, name, **kw):
        return self._add(Boolean, name, **kw)

    def string(self, name, **kw):
        return self._add(String, name, **kw)

    def real_array(self, name: str, attr: str, n: int, *, description: str,
                   unit: str | Sequence[str | None] | None = None,
                   initial_depends: Callable[[int], Sequence[str]] | Sequence[str] | None = None,
                   **kw):
        """Register the elements of the 1-D float array ``self.<attr>`` as ``name[1]`` .. ``name[n]``.

        The getters and setters index the array that ``self.<attr>`` holds at call time (so replacing
        the array, as a state restore does, is safe). ``description`` and ``unit`` may be sequences
        of n entries or a ``str.format`` template with ``{i}`` (1-based); ``initial_depends`` may be
        a function of i.
        """
        for i in range(1, n + 1):
            def getter(j=i - 1):
                return float(getattr(self, attr)[j])

            def setter(value, j=i - 1):
                getattr(self, attr)[j] = value

            causality = kw.get("causality")
            writable = causality in (Fmi2Causality.parameter, Fmi2Causality.input)
            u = unit[i - 1] if isinstance(unit, (list, tuple)) else unit
            d = description[i - 1] if isinstance(description, (list, tuple)) \
                else description.format(i=i)
            deps = initial_depends(i) if callable(initial_depends) else initial_depends
            self.real(f"{name}[{i}]", description=d, unit=u, getter=getter,
                      setter=setter if writable else None, initial_depends=deps, **kw)

    # -- FMI callbacks -----------------------------------------------------------------------
    def _fatal(self, what: str, exc: BaseException) -> FmuError:
        message = f"{what}: {exc}" if str(exc) else f"{what}: {type(exc).__name__}"
        self.log(message, Fmi2Status.error)
        if self._pythonfmu_binary:
            _absorb_double_release(self)
        return FmuError(message)

    def _out_of_order(self, call: str) -> None:
        """Refuse an FMI call the instance's lifecycle state does not allow (fmi2Fatal)."""
        if self._terminated:
            why = "after fmi2Terminate (fmi2Reset first)"
        elif self._initialized:
            why = "after initialization (fmi2Reset first)"
        else:
            return
        raise self._fatal(f"[{self.instance_name}] {call}", RuntimeError(f"called {why}"))

    def enter_initialization_mode(self):
        self._out_of_order("fmi2EnterInitializationMode")

    def exit_initialization_mode(self):
        self._out_of_order("fmi2ExitInitializationMode")
        try:
            self.initialize()
        except Exception as exc:
            self._failure = f"initialization failed: {exc}"
            raise self._fatal(f"[{self.instance_name}] fmi2ExitInitializationMode failed", exc) \
                from None
        self._initialized = True
        self._failure = None

    def do_step(self, current_time: float, step_size: float) -> bool:
        # the usual step passes one test (NaN fails both comparisons of step_size); the checks
        # below say why a step is refused
        if not (self._failure is None and self._initialized and not self._terminated
                and 0.0 < step_size < math.inf and math.isfinite(current_time)):
            if self._failure is not None:
                self.log(f"fmi2DoStep(t={current_time!r}) refused: {self._failure}",
                         Fmi2Status.error)
                return False
            if not self._initialized:
                self.log("fmi2DoStep called before fmi2ExitInitializationMode", Fmi2Status.error)
                return False
            if self._terminated:
                self.log(f"fmi2DoStep(t={current_time!r}) called after fmi2Terminate",
                         Fmi2Status.error)
                return False
            if not (math.isfinite(current_time) and math.isfinite(step_size)
                    and step_size > 0.0):
                self.log(f"fmi2DoStep(t={current_time!r}, h={step_size!r}): h must be finite "
                         f"and > 0", Fmi2Status.error)
                return False
        try:
            self.advance(current_time, step_size)
        except Exception as exc:
            self.log(f"fmi2DoStep(t={current_time!r}, h={step_size!r}) discarded, state kept: "
                     f"{exc}", Fmi2Status.error)
            return False
        self.time = current_time + step_size
        return True

    def terminate(self):
        self._terminated = True

    def _guard(self, what, fn, *args):
        try:
            return fn(*args)
        except KeyError as exc:  # pythonfmu looks value references up in a dict
            raise self._fatal(f"[{self.instance_name}] {what}",
                              LookupError(f"unknown value reference {exc.args[0]!r}")) from None
        except Exception as exc:
            raise self._fatal(f"[{self.instance_name}] {what}", exc) from None

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self.time = float(start_time)

    # Fast paths of get_real, get_integer and set_real: one dict of the getters (setters) per
    # type instead of pythonfmu 0.7.0's loop over its variables with type checks. Kept because
    # measured worth it (in-process, the two paths interleaved, min of 9 x 5000 calls, machine
    # loaded): the plant's 11 outputs 11.8 us against 13.7 us, one Real 0.63 against 0.90 us,
    # set_real of one input 0.51 against 0.98 us; the controller's get_integer 0.51 against
    # 1.19 us: 20-60 % of each call, about 4 us per co-simulation step of the closed loop.
    def get_real(self, vrs):
        # Fast path: one dict of the Real getters. On any failure (unknown or non-Real reference,
        # a getter raising) the checked path runs the call again, which gives pythonfmu's result
        # or error and reports it (getters have no side effects).
        try:
            getters = (self._access or self._accessors())[0]
            return [float(getters[vr]()) for vr in vrs]
        except Exception:
            return self._guard("fmi2GetReal", super().get_real, vrs)

    def get_integer(self, vrs):
        # Fast path as in get_real, with the Integer getters (e.g. the controller's phase, read
        # every step by a recording master)
        try:
            getters = (self._access or self._accessors())[2]
            return [int(getters[vr]()) for vr in vrs]
        except Exception:
            return self._guard("fmi2GetInteger", super().get_integer, vrs)

    def get_boolean(self, vrs):
        return self._guard("fmi2GetBoolean", super().get_boolean, vrs)

    def get_string(self, vrs):
        return self._guard("fmi2GetString", super().get_string, vrs)

    def set_real(self, vrs, values):
        # Fast path as in get_real. On a failure the checked path sets the same values again in
        # the same order (setters only assign), so the outcome and the error are pythonfmu's.
        try:
            setters = (self._access or self._accessors())[1]
            for vr, value in zip(vrs, values):
                setters[vr](value)
        except Exception:
            return self._guard("fmi2SetReal", super().set_real, vrs, values)

    def set_integer(self, vrs, values):
        return self._guard("fmi2SetInteger", super().set_integer, vrs, values)

    def set_boolean(self, vrs, values):
        return self._guard("fmi2SetBoolean", super().set_boolean, vrs, values)

    def set_string(self, vrs, values):
        return self._guard("fmi2SetString", super().set_string, vrs, values)

    # -- FMU state (pythonfmu calls these four by name) --------------------------------------
    def _get_fmu_state(self):
        def capture():
            return {"model": self.modelName, "state": self.capture_state()}
        return self._guard("fmi2GetFMUstate", capture)

    def _set_fmu_state(self, state):
        def restore():
            if not isinstance(state, dict) or "error" in state:
                raise ValueError(state.get("error") if isinstance(state, dict) else
                                 f"not an FMU state: {type(state).__name__}")
            if state.get("model") != self.modelName:
                raise ValueError(f"state of model {state.get('model')!r} given to {self.modelName}")
            self.restore_state(copy.deepcopy(state["state"]))
        return self._guard("fmi2SetFMUstate", restore)

    @classmethod
    def state_to_plain(cls, state: dict[str, Any]) -> dict[str, Any]:
        """Captured state -> plain data, for serialisation (default: it already is plain)."""
        return state

    @classmethod
    def state_from_plain(cls, state: dict[str, Any]) -> dict[str, Any]:
        """Inverse of :meth:`state_to_plain`."""
        return state

    @classmethod
    def _fmu_state_to_bytes(cls, state) -> bytes:
        if "error" in state:  # a rejected buffer stays rejected (raising here would be fatal)
            return encode_state(state)
        return encode_state({"model": state["model"], "state": cls.state_to_plain(state["state"])})

    @classmethod
    def _fmu_state_from_bytes(cls, data: bytes):
        # Called on the class, without an instance to log to: a bad buffer becomes a state that
        # fmi2SetFMUstate refuses with a logged message.
        try:
            decoded = decode_state(data)
            if "error" in decoded:
                return decoded
            return {"model": decoded["model"], "state": cls.state_from_plain(decoded["state"])}
        except Exception as exc:
            return {"error": f"fmi2DeSerializeFMUstate: {exc}"}

    # -- modelDescription (fmu_src/fmi/model_description.py) --------------------------------
    def to_xml(self, model_options: dict | None = None) -> Element:
        options = {**self.model_options, **(model_options or {}),
                   "canGetAndSetFMUstate": True, "canSerializeFMUstate": True}
        return complete(super().to_xml(options), list(self.vars.values()), self._info,
                        self.extra_units)


def tunable(flag: bool) -> Fmi2Variability:
    """Variability of a parameter: tunable (may change between steps) or fixed."""
    return Fmi2Variability.tunable if flag else Fmi2Variability.fixed
