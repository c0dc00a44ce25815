"""Fixed-step co-simulation master on FMPy's low-level FMI 2.0 API, and the run driver.

Split as in libcosim: *execution* (:class:`FmuInstance`, one FMU2Slave with its logger),
*algorithm* (:func:`_step_gauss_seidel`, :func:`_step_jacobi`), *observer*
(:class:`cosim.recorder.CsvRecorder`) and *manipulator* (timed parameter events of the
:class:`cosim.scenario.Plan`). :func:`run` drives either engine (``fmpy`` here,
``libcosim`` in :mod:`cosim.engine_libcosim`) and writes ``result.csv`` and ``summary.json``.

Time grid: ``t_k = t0 + k h`` for ``k = 0 .. n-1``, ``n = (t_stop - t0) / h``; time is computed from
the step count, never by summing ``h``. Row ``k`` of the result holds the sample at ``t_k``.

Initialisation (both algorithms): instantiate, ``setupExperiment(t0, t_stop)``, start values,
``enterInitializationMode``, N sweeps of output -> input transfers (N = number of FMUs),
``exitInitializationMode``.

Gauss-Seidel (default; sampled data, zero computational delay). At ``t_k``, after the events due
at ``t_k``: for each FMU in order, set its inputs from the *current* outputs of their sources, then
``doStep(t_k, h)``. With the order (controller, plant): ``y(t_k)`` -> controller, ``doStep`` gives
``u_k``, ``u_k`` -> plant, plant ``doStep``; the row is ``(y(t_k), u_k, x(t_k), ...)``. In general
the row shows each FMU's values as its consumers saw them: an FMU that feeds a later FMU in the
order (the sampled controller) is read after its ``doStep``, every other FMU (the plant) just
before it. A row is written once complete, so a failing ``doStep`` keeps the row of ``t_k`` only
if nothing still had to be read after it.
The order is the scenario's ``order`` or derived from the connections (cosim.scenario.bind): an
FMU whose output is discrete (sampled) or may feed through from its inputs steps before the FMUs
it feeds; one whose output is continuous and declared free of input dependencies (a plant), or
that has no inputs, steps after them, so that they read its value of ``t_k``.

Jacobi (as libcosim). At ``t_k``, after the events: read every connected output, set every input,
read the row, then every FMU steps. Each FMU sees the others' outputs of ``t_k``, so a controller's
``u`` reaches the plant one step later than with Gauss-Seidel. The row of ``t_k`` then holds a
sampled (discrete-output) FMU's values of its sample ``t_(k-1)`` beside the plant's of ``t_k``;
:func:`sample_offsets` says so per column (``summary.json``: ``sample_offsets``), and the summary's
metrics pair the values of the same sample (cosim.metrics.pair_samples).

Events: at the first grid point ``t_k >= t_event``, before the transfers of ``t_k``; the row at
``t_k`` shows the new value.

Failure: an FMU returning fmi2Discard, fmi2Error or fmi2Fatal stops the run; the rows computed so
far stay in ``result.csv``, the FMU's logged message is reported and the status is ``error``.
"""
from __future__ import annotations

import atexit
import itertools
import operator
import platform
import shutil
import sys
import tempfile
import time as _time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .scenarios.binding import Plan, VarRef
from .scenarios.fmu_files import ModelInfo
from .scenarios.schema import ScenarioError

__all__ = ["RunFailure", "RunOutcome", "FmuInstance", "run_fmpy", "run", "summarise",
           "sample_offsets"]

_STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
_FMI2_ERROR, _FMI2_FATAL = 3, 4
_MAX_OK_MESSAGES = 1000  # status-OK log messages kept per instance (warnings and worse: all)

Progress = Callable[[int, int], None]


class RunFailure(Exception):
    """An FMU failed during the run; ``str()`` is a one-line report."""

    def __init__(self, instance: str | None, function: str, status: int | None, time: float | None,
                 message: str):
        self.instance = instance
        self.function = function
        self.status = status
        self.time = time
        self.message = message
        label = _STATUS[status] if status is not None and 0 <= status < len(_STATUS) else "error"
        where = f"{instance}: " if instance else ""
        at = f" at t = {time:.10g}" if time is not None else ""
        detail = f": {message}" if message else ""
        super().__init__(f"{where}{function} returned {label}{at}{detail}")


@dataclass
class RunOutcome:
    """What an engine reports back to :func:`run`."""

    status: str = "ok"  # ok | error | interrupted
    message: str | None = None
    failed_instance: str | None = None
    steps_completed: int = 0
    messages: list[tuple[str, int, str, str]] = field(default_factory=list)

    def end(self, exc: "RunFailure | KeyboardInterrupt", n_steps: int) -> None:
        """Record how an engine's stepping ended early: a failure or an interruption."""
        if isinstance(exc, KeyboardInterrupt):
            self.status = "interrupted"
            self.message = f"interrupted after {self.steps_completed} of {n_steps} steps"
        else:
            self.status = "error"
            self.message = str(exc)
            self.failed_instance = exc.instance


def _one_line(s: str) -> str:
    return " ".join(str(s).split())


# ---------------------------------------------------------------------------------------------
# Execution: one FMU instance
# ---------------------------------------------------------------------------------------------


class _Batch:
    """Value references of several variables of one instance, grouped by FMI type."""

    def __init__(self, refs: list[VarRef]):
        self.refs = list(refs)
        self.groups: dict[str, tuple[list[int], list[int]]] = {}
        for i, r in enumerate(self.refs):
            kind = "Integer" if r.type == "Enumeration" else r.type
            vrs, pos = self.groups.setdefault(kind, ([], []))
            vrs.append(r.vr)
            pos.append(i)

    @property
    def grouped_positions(self) -> list[int]:
        """Batch positions in the order of ``groups`` (types in first-seen order)."""
        return [p for _vrs, pos in self.groups.values() for p in pos]


_EXTRACTED: dict[tuple[str, str], Path] = {}


def _extracted(model: ModelInfo) -> Path:
    """The directory this FMU file (path and content) is unpacked to, once per process.

    Kept until the process exits: a pythonfmu FMU's Python modules stay imported (cached by
    name) after its instance is freed, and a later instance of the same FMU runs that cached code,
    which may still refer to the first instance's resources directory.
    """
    import fmpy

    key = (str(Path(model.path).resolve()), model.sha256)
    unzip = _EXTRACTED.get(key)
    if unzip is None or not unzip.is_dir():
        if not _EXTRACTED:
            atexit.register(_remove_extracted)
        unzip = Path(tempfile.mkdtemp(prefix=f"nfbc-{model.model_identifier}-"))
        fmpy.extract(str(model.path), unzipdir=str(unzip))
        _EXTRACTED[key] = unzip
    return unzip


def _release_python_state(dll) -> None:
    """Let a pythonfmu 0.7.0 binary drop its interpreter bookkeeping before it is unloaded.

    For FMUs made with pythonfmu's own binary (not the project's FMUs, whose linux64 binary is
    fmu_src/fmi2_python.c and needs nothing): it resets that state from a library destructor that
    runs after its own static objects are destroyed (a use-after-destroy seen under valgrind, and
    occasional aborts at exit); calling its exported ``finalizePythonInterpreter`` first makes that
    destructor a no-op. In a Python host it does not finalise the host's interpreter. FMUs without
    the symbol are left alone.
    """
    fn = getattr(dll, "finalizePythonInterpreter", None)
    if fn is not None:
        fn.restype = None
        fn()


def release_loaded_libraries(model_identifiers=None) -> None:
    """:func:`_release_python_state` for FMU binaries another engine (libcosim) loaded, or, with
    ``model_identifiers=None``, for every FMU binary the process has mapped (e.g. at the end of a
    test session whose tests load FMUs through FMPy directly).

    Finds them among the process's mapped files (Linux) by their model identifier.
    """
    import ctypes

    names = None if model_identifiers is None else {f"{mid}.so" for mid in model_identifiers}
    try:
        with open("/proc/self/maps", encoding="utf-8") as f:
            paths = {line.split(None, 5)[-1].strip() for line in f if line.rstrip().endswith(".so")}
    except OSError:
        return
    for path in sorted(paths):
        if (Path(path).name in names) if names is not None else (
                Path(path).parent.parent.name == "binaries"):
            try:
                _release_python_state(ctypes.CDLL(path))
            except OSError:
                pass


def _remove_extracted() -> None:
    for d in _EXTRACTED.values():
        shutil.rmtree(d, ignore_errors=True)
    _EXTRACTED.clear()


class _LogRouter:
    """Collects the log messages of all instances and attributes each to the instance it names.

    The logger callback an FMU calls is not necessarily the one passed to *its* fmi2Instantiate:
    with pythonfmu 0.7.0 FMUs, every instance in the process was observed to log through the
    callbacks of the FMU whose binary was loaded last (with the right instanceName). Messages are
    therefore routed by the instanceName the FMU passes, and every instance's callbacks are kept
    alive until all instances are freed.
    """

    def __init__(self, sink: list[tuple[str, int, str, str]]):
        self.sink = sink
        self.instances: dict[str, "FmuInstance"] = {}
        self._ok_kept: dict[str, int] = {}

    def __call__(self, fallback: str, instance: bytes | None, status: int,
                 category: bytes | None, message: bytes | None) -> None:
        name = instance.decode("utf-8", "replace") if instance else fallback
        if name not in self.instances:
            name = fallback
        entry = (name, int(status),
                 category.decode("utf-8", "replace") if category else "",
                 message.decode("utf-8", "replace") if message else "")
        target = self.instances.get(name)
        if target is not None:
            target._current.append(entry)
        kept = self._ok_kept.get(name, 0)
        if entry[1] >= 1 or kept < _MAX_OK_MESSAGES:
            self._ok_kept[name] = kept + (entry[1] < 1)
            self.sink.append(entry)


class FmuInstance:
    """An FMI 2.0 co-simulation slave loaded with FMPy, its log messages captured.

    Messages the FMU logs reach ``router`` (a :class:`_LogRouter`) as
    ``(instance, status, category, text)``.
    """

    def __init__(self, name: str, model: ModelInfo, router: _LogRouter):
        import fmpy
        from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFunctions,
                               fmi2CallbackFreeMemoryTYPE, fmi2CallbackLoggerTYPE)

        self.name = name
        self.model = model
        self._current: list[tuple[str, int, str, str]] = []  # logged during the current call
        self.failed: int | None = None  # FMI status of the call that failed
        self.initialized = False
        router.instances[name] = self
        unzip = _extracted(model)

        def logger(_env, instance, status, category, message):
            router(name, instance, status, category, message)

        cb = fmi2CallbackFunctions()
        cb.logger = fmi2CallbackLoggerTYPE(logger)
        cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(fmpy.calloc)
        cb.freeMemory = fmi2CallbackFreeMemoryTYPE(fmpy.free)
        try:
            from fmpy.logging import addLoggerProxy
            from ctypes import byref

            addLoggerProxy(byref(cb))  # formats the variadic message in C
        except Exception:  # pragma: no cover - FMPy ships the proxy for every platform we use
            pass
        self._callbacks = cb  # keep the ctypes callbacks alive as long as the instance
        self._logger = logger
        self.slave = FMU2Slave(guid=model.md.guid, unzipDirectory=str(unzip),
                               modelIdentifier=model.model_identifier, instanceName=name)
        self._loaded = True
        self._instantiated = False

    def call(self, function: str, t: float | None, fn: Callable[..., Any], *args: Any) -> Any:
        """Run one FMI call; turn a failure into :class:`RunFailure` with the FMU's message."""
        from fmpy.fmi1 import FMICallException

        self._current = []
        try:
            return fn(*args)
        except FMICallException as exc:
            self.failed = exc.status
            raise RunFailure(self.name, function, exc.status, t, self._call_message()) \
                from None
        except Exception as exc:
            self.failed = _FMI2_ERROR
            msg = self._call_message() or _one_line(exc)
            raise RunFailure(self.name, function, None, t, msg) from None

    def _call_message(self) -> str:
        """The most severe (latest among equals) message logged during the failing call, after
        the first error-level one when that is less severe: a pythonfmu FMU logs what went wrong
        as an error and then only 'Fatal py exception encountered ... unknown error'."""
        if not self._current:
            return ""
        worst = max(m[1] for m in self._current)
        pick = _one_line([m for m in self._current if m[1] == worst][-1][3])
        first_error = next((m for m in self._current if _FMI2_ERROR <= m[1] < worst), None)
        if first_error is not None:
            return f"{_one_line(first_error[3])} ({pick})"
        return pick

    def instantiate(self) -> None:
        try:
            self.call("fmi2Instantiate", None, self.slave.instantiate, False, self._callbacks,
                      True)
        except RunFailure:
            # A failed fmi2Instantiate returns no instance to free; with pythonfmu the failure
            # is a Python exception (as fatal as any other), so the library must stay loaded.
            self.failed = _FMI2_FATAL
            raise
        self._instantiated = True

    def get(self, batch: _Batch, t: float | None = None) -> list[Any]:
        out: list[Any] = [None] * len(batch.refs)
        for kind, (vrs, pos) in batch.groups.items():
            if kind == "Real":
                vals = self.call("fmi2GetReal", t, self.slave.getReal, vrs)
            elif kind == "Integer":
                vals = self.call("fmi2GetInteger", t, self.slave.getInteger, vrs)
            else:
                vals = self.call("fmi2GetBoolean", t, self.slave.getBoolean, vrs)
            for p, v in zip(pos, vals):
                out[p] = v
        return out

    def set(self, batch: _Batch, values: list[Any], t: float | None = None) -> None:
        for kind, (vrs, pos) in batch.groups.items():
            vals = [values[p] for p in pos]
            if kind == "Real":
                self.call("fmi2SetReal", t, self.slave.setReal, vrs, [float(v) for v in vals])
            elif kind == "Integer":
                self.call("fmi2SetInteger", t, self.slave.setInteger, vrs, [int(v) for v in vals])
            elif kind == "Boolean":
                self.call("fmi2SetBoolean", t, self.slave.setBoolean, vrs, [bool(v) for v in vals])
            else:
                self.call("fmi2SetString", t, self.slave.setString, vrs, [str(v) for v in vals])

    def do_step(self, t: float, h: float) -> None:
        self.call("fmi2DoStep", t, self.slave.doStep, t, h)

    # -- prepared calls for the stepping loop ------------------------------------------------
    def _c_functions(self) -> dict[str, Any] | None:
        """The FMU's FMI functions as FMPy bound them (argument types set), or None.

        None when FMPy logs the calls (``fmiCallLogger``) or keeps them elsewhere than in
        ``_functions`` (another FMPy version): then the prepared calls use FMPy's wrappers.
        """
        if getattr(self.slave, "fmiCallLogger", None) is not None:
            return None
        functions = getattr(self.slave, "_functions", None)
        return functions if isinstance(functions, dict) else None

    def _failure(self, function: str, status: int | None, t: float | None,
                 exc: BaseException | None = None) -> RunFailure:
        """What :meth:`call` raises for a failed call (status > fmi2Warning, or an exception)."""
        if status is not None:
            self.failed = status
            return RunFailure(self.name, function, status, t, self._call_message())
        self.failed = _FMI2_ERROR
        return RunFailure(self.name, function, None, t, self._call_message() or _one_line(exc))

    def reader(self, batch: _Batch, grouped: bool = False) -> Callable[[float | None], list[Any]]:
        """``t -> self.get(batch, t)``, with the value-reference and value arrays made once.

        Calls the FMU's C functions directly (FMPy's ``getReal`` builds both arrays and checks the
        status in two Python frames per call); the values, their types and the failures
        (:class:`RunFailure` with the FMU's message) are those of :meth:`get`. With ``grouped``
        the values come in the order of ``batch.grouped_positions`` (no reordering of a batch of
        several types).
        """
        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        functions = self._c_functions()
        ctypes_of = {"Real": fmi2Real, "Integer": fmi2Integer, "Boolean": fmi2Boolean}
        if functions is None or not batch.groups or any(k not in ctypes_of for k in batch.groups):
            if grouped:
                order = batch.grouped_positions
                return lambda t: list(map(self.get(batch, t).__getitem__, order))
            return lambda t: self.get(batch, t)
        calls = []
        for kind, (vrs, pos) in batch.groups.items():
            name = f"fmi2Get{kind}"
            n = len(vrs)
            calls.append((name, functions[name], (fmi2ValueReference * n)(*vrs), n,
                          (ctypes_of[kind] * n)(), pos))
        component = self.slave.component

        if len(calls) == 1:  # one type: the values come back in the batch's order
            name, fn, vr, n, buf, _pos = calls[0]

            def read(t):
                self._current = []
                try:
                    status = fn(component, vr, n, buf)
                except Exception as exc:
                    raise self._failure(name, None, t, exc) from None
                if status > 1:
                    raise self._failure(name, status, t)
                return buf[:]
            return read

        def read_grouped(t):
            out: list[Any] = []
            for name, fn, vr, n, buf, _pos in calls:
                self._current = []
                try:
                    status = fn(component, vr, n, buf)
                except Exception as exc:
                    raise self._failure(name, None, t, exc) from None
                if status > 1:
                    raise self._failure(name, status, t)
                out += buf
            return out
        if grouped:
            return read_grouped

        # the batch's own order: where each of its variables stands in the grouped values
        order = batch.grouped_positions
        back = operator.itemgetter(*sorted(range(len(order)), key=order.__getitem__))
        return lambda t: list(back(read_grouped(t)))

    def writer(self, batch: _Batch) -> Callable[[list[Any], float | None], None]:
        """``(values, t) -> self.set(batch, values, t)``, with its arrays made once (as
        :meth:`reader`); values converted as by :meth:`set` (float, int, bool)."""
        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        functions = self._c_functions()
        types = {"Real": (fmi2Real, float), "Integer": (fmi2Integer, int),
                 "Boolean": (fmi2Boolean, bool)}
        if functions is None or not batch.groups or any(k not in types for k in batch.groups):
            return lambda values, t: self.set(batch, values, t)
        calls = []
        for kind, (vrs, pos) in batch.groups.items():
            name = f"fmi2Set{kind}"
            n = len(vrs)
            ctype, convert = types[kind]
            calls.append((name, functions[name], (fmi2ValueReference * n)(*vrs), n,
                          (ctype * n)(), pos, convert))
        component = self.slave.component

        if len(calls) == 1 and calls[0][3] == 1:  # one scalar (a connection): no loop
            name, fn, vr, n, buf, (p,), convert = calls[0]

            def write_one(values, t):
                buf[0] = convert(values[p])
                self._current = []
                try:
                    status = fn(component, vr, 1, buf)
                except Exception as exc:
                    raise self._failure(name, None, t, exc) from None
                if status > 1:
                    raise self._failure(name, status, t)
            return write_one

        def write(values, t):
            for name, fn, vr, n, buf, pos, convert in calls:
                buf[:] = [convert(values[p]) for p in pos]
                self._current = []
                try:
                    status = fn(component, vr, n, buf)
                except Exception as exc:
                    raise self._failure(name, None, t, exc) from None
                if status > 1:
                    raise self._failure(name, status, t)
        return write

    def stepper(self, h: float) -> Callable[[float], None]:
        """``t -> self.do_step(t, h)`` through the FMU's C function (as :meth:`reader`)."""
        from fmpy.fmi2 import fmi2True

        functions = self._c_functions()
        if functions is None:
            return lambda t: self.do_step(t, h)
        fn, component, h = functions["fmi2DoStep"], self.slave.component, float(h)

        def step(t):
            self._current = []
            try:
                status = fn(component, t, h, fmi2True)
            except Exception as exc:
                raise self._failure("fmi2DoStep", None, t, exc) from None
            if status > 1:
                raise self._failure("fmi2DoStep", status, t)
        return step

    def close(self) -> None:
        """End the instance as FMI 2.0 allows after its last status; never raises.

        After fmi2Fatal no function may be called any more (the instance is left as it is;
        freeing a pythonfmu FMU then corrupts the interpreter's heap); after
        fmi2Error only fmi2FreeInstance; otherwise fmi2Terminate and fmi2FreeInstance. FMPy's
        freeInstance also unloads the shared library.
        """
        if self.failed is not None and self.failed >= _FMI2_FATAL:
            self._instantiated = self._loaded = False  # the library stays loaded
        if self._loaded and not self._instantiated:
            try:
                self.slave.freeLibrary()
            except Exception:
                pass
            self._loaded = False
        if self._instantiated:
            if self.initialized and (self.failed is None or self.failed < _FMI2_ERROR):
                try:
                    self.slave.terminate()
                except Exception:
                    pass
            try:
                self.slave.fmi2FreeInstance(self.slave.component)
                _release_python_state(self.slave.dll)
                self.slave.freeLibrary()
            except Exception:
                pass
            self._instantiated = False
            self._loaded = False


# ---------------------------------------------------------------------------------------------
# Algorithm: the FMPy engine
# ---------------------------------------------------------------------------------------------


@dataclass
class _Wiring:
    """Per destination instance: the connections feeding it, batched per source."""

    # dst -> list of (src, src batch, dst batch)
    into: dict[str, list[tuple[str, _Batch, _Batch]]]
    # instance -> batch of its recorded variables, and each column's (instance, index)
    rec: dict[str, _Batch]
    rec_pos: list[tuple[str, int]]
    # (src, dst) -> [(position in the batch, cosim.faults.FaultState)]
    faults: dict[tuple[str, str], list] = field(default_factory=dict)

    def deliver(self, src: str, dst: str, vals: list, t: float | None) -> list:
        """The values a destination receives: faulted where the scenario says so."""
        faults = self.faults.get((src, dst))
        if not faults or t is None:
            return vals
        vals = list(vals)
        for pos, state in faults:
            vals[pos] = state.apply(vals[pos], t)
        return vals


def _wiring(plan: Plan) -> _Wiring:
    into: dict[str, list[tuple[str, _Batch, _Batch]]] = {}
    pairs: dict[tuple[str, str], tuple[list[VarRef], list[VarRef]]] = {}
    for a, b in plan.connections:
        srcs, dsts = pairs.setdefault((a.instance, b.instance), ([], []))
        srcs.append(a)
        dsts.append(b)
    for (src, dst), (srcs, dsts) in pairs.items():
        into.setdefault(dst, []).append((src, _Batch(srcs), _Batch(dsts)))
    from .faults import FaultState

    faults: dict[tuple[str, str], list] = {}
    for f in plan.scenario.faults:
        srcs, dsts = pairs[(f.src[0], f.dst[0])]
        pos = [i for i, (a, b) in enumerate(zip(srcs, dsts))
               if (a.instance, a.name) == f.src and (b.instance, b.name) == f.dst][0]
        faults.setdefault((f.src[0], f.dst[0]), []).append((pos, FaultState(f, plan.scenario.step)))
    rec_refs: dict[str, list[VarRef]] = {}
    rec_pos = []
    for _col, r in plan.record:
        lst = rec_refs.setdefault(r.instance, [])
        rec_pos.append((r.instance, len(lst)))
        lst.append(r)
    return _Wiring(into, {k: _Batch(v) for k, v in rec_refs.items()}, rec_pos, faults)


def _transfer_into(fmus: dict[str, FmuInstance], w: _Wiring, dst: str, t: float | None) -> None:
    for src, sb, db in w.into.get(dst, ()):
        fmus[dst].set(db, w.deliver(src, dst, fmus[src].get(sb, t), t), t)


def _transfer_jacobi(fmus: dict[str, FmuInstance], w: _Wiring, t: float | None) -> None:
    staged = [(dst, db, w.deliver(src, dst, fmus[src].get(sb, t), t))
              for dst, lst in w.into.items() for src, sb, db in lst]
    for dst, db, vals in staged:
        fmus[dst].set(db, vals, t)


def _read_row(fmus: dict[str, FmuInstance], w: _Wiring, t: float) -> list[Any]:
    got = {inst: fmus[inst].get(b, t) for inst, b in w.rec.items()}
    return [got[inst][i] for inst, i in w.rec_pos]


def _post_step_readers(plan: Plan) -> set[str]:
    """Gauss-Seidel: the instances whose row values are read after their doStep (they feed an
    FMU later in the order, which consumed those post-step outputs)."""
    pos = {name: i for i, name in enumerate(plan.order)}
    return {a.instance for a, b in plan.connections if pos[b.instance] > pos[a.instance]}


def sample_offsets(plan: Plan) -> dict[str, int]:
    """Per recorded column: row ``k`` holds its value of sample ``t_(k + offset)``.

    An output is read either before its FMU's ``doStep(t_k, h)`` (Jacobi, FMPy's or libcosim's:
    every FMU; Gauss-Seidel: the FMUs not in :func:`_post_step_readers`) or after it. A continuous
    output is the value at the time it is read: ``t_k`` before the step (0), ``t_(k+1)`` after it
    (+1). A discrete output (a sampled controller's ``u``, ``y_d``) changes only in a ``doStep``,
    where it takes the sample of the communication point the step starts from: after
    ``doStep(t_k)`` it is the sample of ``t_k`` (0), before it the sample of ``t_(k-1)`` (-1);
    with a sampled controller stepped at h = T/n (:attr:`Plan.rows_per_sample` n > 1), its last
    sample before a sample instant's row is n rows back (-n; the summary's metrics use the sample
    instants' rows only). An input holds what its connection set at ``t_k``, its source's value
    (the source's offset); an unconnected input or a parameter is 0. cosim.metrics.pair_samples
    uses these to pair ``y`` with ``y_d`` of the same sample, whatever the algorithm
    (Gauss-Seidel: all 0).
    """
    post = _post_step_readers(plan) if plan.algorithm == "gauss-seidel" else set()
    source = {(b.instance, b.name): a for a, b in plan.connections}

    def offset(r: VarRef) -> int:
        if r.causality == "input":
            src = source.get((r.instance, r.name))
            return 0 if src is None else offset(src)
        if r.causality not in ("output", "local"):
            return 0                                # parameters: constant within the run
        after = r.instance in post
        if r.variability == "continuous":
            return 1 if after else 0
        if r.variability == "discrete":
            return 0 if after else -plan.rows_per_sample
        return 0

    return {column: offset(r) for column, r in plan.record}


def _early_readers(plan: Plan, w: _Wiring, post: set[str]) -> set[str]:
    """Gauss-Seidel: the instances whose row values, read before their doStep, may as well be read
    at the start of the step: each recorded variable is a parameter, or an output whose declared
    dependencies (FMI 2.0 ModelStructure) include none of the inputs that the step's connections
    set into the instance. Nothing else touches the instance before its doStep, so both reads give
    the same values, and a connection from it then takes them from the one read."""
    early = set()
    for name, batch in w.rec.items():
        if name in post:
            continue
        md = plan.models[name].md
        set_into = {(r.vr, r.type) for _src, _sb, db in w.into.get(name, ()) for r in db.refs}
        deps = {(u.variable.valueReference, u.variable.type): u.dependencies
                for u in getattr(md, "outputs", None) or ()}
        ok = True
        for r in batch.refs:
            if r.causality == "output":
                d = deps.get((r.vr, r.type))
                ok = d is not None and not any((v.valueReference, v.type) in set_into for v in d)
            else:
                ok = r.causality in ("parameter", "calculatedParameter")
            if not ok:
                break
        if ok:
            early.add(name)
    return early


def _gauss_seidel_step(fmus: dict[str, FmuInstance], w: _Wiring, order: list[str],
                       post: set[str], h: float, recorder: Any,
                       early: set[str] = frozenset()) -> Callable[[float], None]:
    """One Gauss-Seidel step at ``t`` (after the events) as prepared calls, made once per run.

    The calls and the row are those of the loop this replaces: for each FMU in ``order``, its
    inputs from the current outputs of their sources (faulted where the scenario says so), its
    recorded values before its doStep (or after it, for the instances in ``post``), its doStep;
    the row is written as soon as its last value is read (first, with no recorded variables).
    A connection whose source values were all just read for the row, with no set or doStep of
    that instance since, takes them from that read instead of asking the FMU again (FMI 2.0: a
    get does not change the FMU, so it would return the same values). The instances in ``early``
    (:func:`_early_readers`) are read for the row at the start of the step; the sets into them do
    not change those values, and the row is still written at the same point of the step.
    """
    ops: list[Callable[[float], None]] = []
    parts: list[Any] = [None] * len(w.rec)  # the recorded values of each instance, this step
    slot = {name: i for i, name in enumerate(w.rec)}
    offsets, at = {}, 0
    for name, batch in w.rec.items():
        offsets[name], at = at, at + len(batch.refs)
    # column -> index in the parts joined (each part in the order of its batch's groups)
    where = {name: {p: k for k, p in enumerate(b.grouped_positions)} for name, b in w.rec.items()}
    pick = [offsets[inst] + where[inst][i] for inst, i in w.rec_pos]
    write_row = recorder.write_row

    fresh: set[str] = set()  # instances whose parts[] are current at this point of the step

    def recorded(src: str, sb: _Batch) -> Callable[[float], list[Any]] | None:
        """Read ``sb`` from the values just recorded of ``src``, if they hold all of it."""
        if src not in fresh:
            return None
        known = {(r.vr, r.type): k for k, r in enumerate(w.rec[src].refs)}
        if any((r.vr, r.type) not in known or r.type == "String" for r in sb.refs):
            return None
        i, order = slot[src], where[src]
        index = [order[known[(r.vr, r.type)]] for r in sb.refs]
        if len(index) == 1:
            (k,) = index
            return lambda t: [parts[i][k]]
        return lambda t: [parts[i][k] for k in index]

    def transfer(src: str, sb: _Batch, dst: str, db: _Batch) -> Callable[[float], None]:
        read = recorded(src, sb) or fmus[src].reader(sb)
        write = fmus[dst].writer(db)
        if (src, dst) in w.faults:
            deliver = w.deliver
            return lambda t: write(deliver(src, dst, read(t), t), t)
        return lambda t: write(read(t), t)

    def record(name: str) -> Callable[[float], None]:
        read, i = fmus[name].reader(w.rec[name], grouped=True), slot[name]

        def get(t):
            parts[i] = read(t)
        return get

    gather = operator.itemgetter(*pick) if len(pick) > 1 else (lambda seq: (seq[pick[0]],))
    chain = itertools.chain.from_iterable

    def row(t):
        write_row(t, gather(parts[0] if len(parts) == 1 else list(chain(parts))))

    if not w.rec:
        ops.append(lambda t: write_row(t, []))
    read_so_far = 0
    first = [name for name in order if name in early and name in w.rec and name not in post]
    for name in first:
        ops.append(record(name))
        fresh.add(name)
    for name in order:
        for src, sb, db in w.into.get(name, ()):
            ops.append(transfer(src, sb, name, db))
            if name not in first:
                fresh.discard(name)
        for when in ("pre", "post"):
            if when == "post":
                ops.append(fmus[name].stepper(h))
                fresh.discard(name)
            if name in w.rec and (name in post) == (when == "post"):
                if name not in first:
                    ops.append(record(name))
                    fresh.add(name)
                read_so_far += 1
                if read_so_far == len(w.rec):
                    ops.append(row)

    def step(t):
        for op in ops:
            op(t)
    return step


def run_fmpy(plan: Plan, recorder: Any, progress: Progress | None = None) -> RunOutcome:
    """Execute ``plan`` with the FMPy master, writing rows to ``recorder``."""
    sc = plan.scenario
    n, h, t0 = sc.n_steps, sc.step, sc.start_time
    outcome = RunOutcome()
    router = _LogRouter(outcome.messages)
    w = _wiring(plan)
    events_at: dict[int, list] = {}
    for ev in plan.events:
        events_at.setdefault(ev.k, []).append(ev)
    fmus: dict[str, FmuInstance] = {}
    try:
        try:
            for f in sc.fmus:
                fmus[f.name] = FmuInstance(f.name, plan.models[f.name], router)
        except RunFailure:
            raise
        except Exception as exc:
            raise RunFailure(f.name, "load", None, None, _one_line(exc)) from None
        order = list(plan.order)
        for name in order:
            fmus[name].instantiate()
        for name in order:
            fmus[name].call("fmi2SetupExperiment", t0, fmus[name].slave.setupExperiment,
                            None, t0, sc.stop_time)
        starts: dict[str, list[tuple[VarRef, Any]]] = {}
        for r, v in plan.start:
            starts.setdefault(r.instance, []).append((r, v))
        for name, items in starts.items():
            fmus[name].set(_Batch([r for r, _ in items]), [v for _, v in items], t0)
        for name in order:
            fmus[name].call("fmi2EnterInitializationMode", t0,
                            fmus[name].slave.enterInitializationMode)
        for _sweep in range(len(order)):
            if plan.algorithm == "jacobi":
                _transfer_jacobi(fmus, w, t0)
            else:
                for name in order:
                    _transfer_into(fmus, w, name, t0)
        for name in order:
            fmus[name].call("fmi2ExitInitializationMode", t0,
                            fmus[name].slave.exitInitializationMode)
            fmus[name].initialized = True

        if plan.algorithm == "jacobi":
            def step(t):
                _transfer_jacobi(fmus, w, t)
                recorder.write_row(t, _read_row(fmus, w, t))
                for name in order:
                    fmus[name].do_step(t, h)
        else:
            post = _post_step_readers(plan)
            step = _gauss_seidel_step(fmus, w, order, post, h, recorder,
                                      _early_readers(plan, w, post))
        for k in range(n):
            t = t0 + k * h
            if k in events_at:
                for ev in events_at[k]:
                    fmus[ev.target.instance].set(_Batch([ev.target]), [ev.value], t)
            step(t)
            outcome.steps_completed = k + 1
            if progress is not None:
                progress(k + 1, n)
    except (RunFailure, KeyboardInterrupt) as exc:
        outcome.end(exc, n)
    finally:
        for inst in fmus.values():
            inst.close()
        if fmus:
            _reset_fmpy_log_proxy()
    return outcome


_PROCESS_LOGGER: list[Any] = []  # callbacks FMPy's log proxy may point at after a run


def _reset_fmpy_log_proxy() -> None:
    """Point FMPy's C log proxy back at a logger that lives as long as the process.

    ``fmpy.logging.addLoggerProxy`` keeps one global target, the logger of the last callbacks it
    was given (here: an instance's, freed with it). FMPy's default callbacks log through that
    proxy too, so after a run an FMU instantiated with them (``fmpy.simulate_fmu``,
    ``FMU2Slave.instantiate()``) called a freed ctypes thunk: a segmentation fault when an FMU
    logged (seen with a container FMU instantiated after a run). FMPy's own ``printLogMessage``
    is the target it has before any run.
    """
    try:
        from ctypes import byref

        from fmpy.fmi2 import fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, printLogMessage
        from fmpy.logging import addLoggerProxy
    except Exception:  # pragma: no cover - FMPy ships the proxy for every platform we use
        return
    if not _PROCESS_LOGGER:
        _PROCESS_LOGGER.append((fmi2CallbackFunctions(), fmi2CallbackLoggerTYPE(printLogMessage)))
    cb, thunk = _PROCESS_LOGGER[0]
    cb.logger = thunk  # addLoggerProxy swaps it for the proxy; the thunk is kept alive above
    addLoggerProxy(byref(cb))


# ---------------------------------------------------------------------------------------------
# Run driver: engine + recorder + summary
# ---------------------------------------------------------------------------------------------


def _versions() -> dict[str, str]:
    import numpy

    out = {"python": platform.python_version(), "numpy": numpy.__version__}
    for mod in ("fmpy", "pythonfmu", "libcosimpy"):
        try:
            if mod == "libcosimpy":
                from libcosimpy.__about__ import __version__ as v
            else:
                v = __import__(mod).__version__
            out[mod] = v
        except Exception:
            out[mod] = None
    return out


def summarise(plan: Plan, recorder: Any, outcome: RunOutcome, engine: str,
              wall_time: float) -> dict[str, Any]:
    """The content of ``summary.json``.

    ``metrics`` are :func:`cosim.metrics.tracking_metrics` of the columns named in the scenario's
    ``[metrics]`` (e = y - y_d) from ``metrics.from_time`` on, each value paired with those of the
    same sample (``sample_offsets``: per column, row ``k`` holds sample ``t_(k + offset)``, see
    :func:`sample_offsets`; with Jacobi a sampled controller's columns are one sample late, and the
    last sample, whose controller values were never read, is left out), taken at the sample
    instants of a sampled controller stepped at h = T/n (every n-th row,
    :attr:`Plan.rows_per_sample`); ``wall_time_s`` is the wall-clock time of the engine (loading,
    initialisation, stepping, recording); ``real_time_factor`` is simulated seconds per wall-clock
    second (> 1: faster than real time).
    """
    import numpy as np

    from . import metrics as M

    sc = plan.scenario
    ms = sc.metrics
    t = recorder.column("time")
    y, yd, u = recorder.column(ms.y), recorder.column(ms.y_d), recorder.column(ms.u)
    t_end = sc.stop_time if outcome.status == "ok" else (
        (t[-1] + sc.step) if t is not None and t.size else None)
    applied = [ev for ev in plan.events if ev.k <= outcome.steps_completed]
    offsets = sample_offsets(plan)
    if y is not None and yd is not None and u is not None:
        rows = np.arange(t.size, dtype=float)
        ts, (ys, yds, us, rs) = M.pair_samples(
            t, (y, yd, u, rows), [offsets.get(c, 0) for c in (ms.y, ms.y_d, ms.u)] + [0])
        n = plan.rows_per_sample
        if n > 1:
            # a sampled controller stepped at h = T/n: its y_d and u are those of its last
            # sample; e = y - y_d is taken at the sample instants, every n-th row
            keep = rs.astype(np.int64) % n == 0
            ts, ys, yds, us = ts[keep], ys[keep], yds[keep], us[keep]
        met = M.tracking_metrics(ts, ys - yds, us, sorted({ev.t_applied for ev in applied}),
                                 threshold=ms.threshold, t_from=sc.metrics_from, t_end=t_end)
    else:
        missing = [c for c, a in ((ms.y, y), (ms.y_d, yd), (ms.u, u)) if a is None]
        met = {"unavailable": f"columns not recorded: {', '.join(missing)}"}
    simulated = (outcome.steps_completed * sc.step)
    return {
        "scenario": sc.name,
        "scenario_file": sc.source,
        "description": sc.description,
        "status": outcome.status,
        "message": outcome.message,
        "failed_instance": outcome.failed_instance,
        "engine": engine,
        "algorithm": plan.algorithm,
        "order": list(plan.order) if plan.algorithm == "gauss-seidel" else None,
        "start_time": sc.start_time,
        "stop_time": sc.stop_time,
        "step": sc.step,
        "steps": sc.n_steps,
        "steps_completed": outcome.steps_completed,
        "rows": recorder.n_rows,
        "last_time": recorder.last_time,
        "start_values": {r.qualified: v for r, v in plan.start},
        "events": [{"time": ev.time, "applied_at": ev.t_applied, "set": ev.target.qualified,
                    "value": ev.value} for ev in plan.events],
        "metrics": met,
        "sample_offsets": offsets,
        "wall_time_s": wall_time,
        "simulated_s": simulated,
        "real_time_factor": (simulated / wall_time) if wall_time > 0 else None,
        "versions": _versions(),
        "fmus": {name: {"path": m.path, "sha256": m.sha256, "model_name": m.md.modelName,
                        "guid": m.md.guid, "generation_tool": m.md.generationTool}
                 for name, m in plan.models.items()},
        "fmu_messages": [
            {"instance": i, "status": _STATUS[s] if 0 <= s < len(_STATUS) else s, "text": txt}
            for i, s, _c, txt in outcome.messages if s >= 1
        ][-20:],
    }


def run(plan: Plan, out_dir: Path, engine: str = "fmpy", progress: Progress | None = None,
        flush_every: int = 100) -> tuple[RunOutcome, dict[str, Any]]:
    """Run ``plan`` with ``engine``; write ``out_dir/result.csv`` and ``out_dir/summary.json``."""
    from .recorder import CsvRecorder, write_summary

    if engine == "libcosim":
        from .engine_libcosim import check_plan

        check_plan(plan)
    elif engine != "fmpy":
        raise ScenarioError(f"unknown engine {engine!r} (fmpy or libcosim)")
    out_dir = Path(out_dir)
    (out_dir / "messages.log").unlink(missing_ok=True)  # a previous run's
    t_wall = _time.perf_counter()
    # rows go to disk only (memory flat in the run length); the summary reads its columns back
    with CsvRecorder(out_dir, plan.columns, flush_every=flush_every, keep=()) as rec:
        if engine == "fmpy":
            outcome = run_fmpy(plan, rec, progress)
        else:
            from .engine_libcosim import run_libcosim

            outcome = run_libcosim(plan, rec, progress)
        wall = _time.perf_counter() - t_wall
    summary = summarise(plan, rec, outcome, engine, wall)
    write_summary(out_dir, summary)
    _write_messages(out_dir, outcome.messages)
    return outcome, summary


def _write_messages(out_dir: Path, messages: list[tuple[str, int, str, str]]) -> None:
    if not messages:
        return
    with open(Path(out_dir) / "messages.log", "w", encoding="utf-8") as f:
        for inst, status, cat, txt in messages:
            label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
            f.write(f"[{label}] {inst} {cat}: {_one_line(txt)}\n")


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use the `nfbc` command (cosim.cli)")
