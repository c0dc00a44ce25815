"""Execution: one FMI 2.0 co-simulation slave loaded with FMPy, its log, its prepared calls.

:class:`FmuInstance` wraps an ``fmpy.fmi2.FMU2Slave``: every call's failure becomes a
:class:`cosim.engine.base.RunFailure` carrying the FMU's own message; :meth:`FmuInstance.reader`,
:meth:`~FmuInstance.writer` and :meth:`~FmuInstance.stepper` are the calls of the stepping loop with
their value-reference and value arrays made once. :class:`Batch` groups the variables of one call
by FMI type. Also here: where an FMU is unpacked (once per process), and the process-wide clean-up
of pythonfmu binaries and of FMPy's log proxy.
"""
from __future__ import annotations

import atexit
import operator
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable

from ..scenarios.binding import VarRef
from ..scenarios.fmu_files import ModelInfo
from .base import FMI2_ERROR, FMI2_FATAL, RunFailure, one_line

from fmpy.fmi1 import FMICallException

__all__ = ["Batch", "FmuInstance", "LogRouter", "release_loaded_libraries", "reset_fmpy_log_proxy"]

_MAX_OK_MESSAGES = 1000  # status-OK log messages kept per instance (warnings and worse: all)


class Batch:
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


class LogRouter:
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

    Messages the FMU logs reach ``router`` (a :class:`LogRouter`) as
    ``(instance, status, category, text)``.
    """

    def __init__(self, name: str, model: ModelInfo, router: LogRouter):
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
        self._current = []
        try:
            return fn(*args)
        except FMICallException as exc:
            raise self._failure(function, exc.status, t) from None
        except Exception as exc:
            raise self._failure(function, None, t, exc) from None

    def _checked(self, function: str, t: float | None, fn: Callable[..., int], *args: Any) -> None:
        """One prepared FMI call (:meth:`reader`, :meth:`writer`, :meth:`stepper`): as
        :meth:`call` (the messages of the previous call dropped), and a returned status above
        fmi2Warning is a failure too (FMPy's wrappers raise ``FMICallException`` for it)."""
        if self._current:
            self._current = []
        try:
            status = fn(*args)
        except FMICallException as exc:
            raise self._failure(function, exc.status, t) from None
        except Exception as exc:
            raise self._failure(function, None, t, exc) from None
        if status > 1:
            raise self._failure(function, status, t)

    def _call_message(self) -> str:
        """The most severe (latest among equals) message logged during the failing call, after
        the first error-level one when that is less severe: a pythonfmu FMU logs what went wrong
        as an error and then only 'Fatal py exception encountered ... unknown error'."""
        if not self._current:
            return ""
        worst = max(m[1] for m in self._current)
        pick = one_line([m for m in self._current if m[1] == worst][-1][3])
        first_error = next((m for m in self._current if FMI2_ERROR <= m[1] < worst), None)
        if first_error is not None:
            return f"{one_line(first_error[3])} ({pick})"
        return pick

    def instantiate(self) -> None:
        try:
            self.call("fmi2Instantiate", None, self.slave.instantiate, False, self._callbacks,
                      True)
        except RunFailure:
            # A failed fmi2Instantiate returns no instance to free; with pythonfmu the failure
            # is a Python exception (as fatal as any other), so the library must stay loaded.
            self.failed = FMI2_FATAL
            raise
        self._instantiated = True

    def get(self, batch: Batch, t: float | None = None) -> list[Any]:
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

    def set(self, batch: Batch, values: list[Any], t: float | None = None) -> None:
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
    _PREPARED = ("fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2SetReal",
                 "fmi2SetInteger", "fmi2SetBoolean", "fmi2DoStep")

    def _fmi_functions(self) -> dict[str, Callable[..., int]] | None:
        """The FMI 2.0 functions of this slave for the prepared calls, or None.

        Each takes the C arguments (``component``, the arrays made once by the prepared calls,
        ``ctypes.c_size_t`` counts) and returns the status. They are the FMU library's own
        functions, called with the FMI 2.0 C signatures (fmi2Functions.h) as ctypes function
        objects of their own (``dll[name]``: the get/set ones without ``argtypes``, their
        arguments passed as the C types they are; ``fmi2DoStep`` with its three scalar types):
        no Python layer between the master and the FMU per call. When FMPy logs FMI calls
        (``FMU2Slave.fmiCallLogger`` set) they are FMPy's public ``FMU2Slave.fmi2GetReal`` ...
        instead (which log the call, and raise ``FMICallException`` above fmi2Warning). None
        (then the prepared calls use ``getReal`` ...) when the library or FMPy has not all of them.
        """
        import ctypes

        slave = self.slave
        if getattr(slave, "fmiCallLogger", None) is None and getattr(slave, "dll", None) is not None:
            try:
                functions = {name: slave.dll[name] for name in self._PREPARED}
            except (AttributeError, OSError):
                return None
            for name, fn in functions.items():
                fn.restype = ctypes.c_int
            functions["fmi2DoStep"].argtypes = (ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                                                ctypes.c_int)
            return functions
        functions = {name: getattr(slave, name, None) for name in self._PREPARED}
        return None if any(f is None for f in functions.values()) else functions

    def _component(self):
        """The instance's ``fmi2Component`` as a ``ctypes.c_void_p`` (the C argument)."""
        import ctypes

        return ctypes.c_void_p(self.slave.component)

    def _failure(self, function: str, status: int | None, t: float | None,
                 exc: BaseException | None = None) -> RunFailure:
        """What :meth:`call` raises for a failed call (status > fmi2Warning, or an exception)."""
        if status is not None:
            self.failed = status
            return RunFailure(self.name, function, status, t, self._call_message())
        self.failed = FMI2_ERROR
        return RunFailure(self.name, function, None, t, self._call_message() or one_line(exc))

    def reader(self, batch: Batch, grouped: bool = False) -> Callable[[float | None], list[Any]]:
        """``t -> self.get(batch, t)``, with the value-reference and value arrays made once.

        Calls the FMU's ``fmi2GetReal`` ... (:meth:`_fmi_functions`) on arrays made once
        (FMPy's ``getReal`` builds both arrays at every call); the values, their types and the
        failures (:class:`RunFailure` with the FMU's message) are those of :meth:`get`. With
        ``grouped`` the values come in the order of ``batch.grouped_positions`` (no reordering of
        a batch of several types).
        """
        import ctypes

        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        functions = self._fmi_functions()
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
            calls.append((name, functions[name], (fmi2ValueReference * n)(*vrs),
                          ctypes.c_size_t(n), (ctypes_of[kind] * n)()))
        component = self._component()
        checked = self._checked

        if len(calls) == 1:  # one type: the values come back in the batch's order
            name, fn, vr, n, buf = calls[0]

            def read(t):
                checked(name, t, fn, component, vr, n, buf)
                return buf[:]
            return read

        def read_grouped(t):
            out: list[Any] = []
            for name, fn, vr, n, buf in calls:
                checked(name, t, fn, component, vr, n, buf)
                out += buf[:]             # a slice: a list made in C (iterating the array is slower)
            return out
        if grouped:
            return read_grouped

        # the batch's own order: where each of its variables stands in the grouped values
        order = batch.grouped_positions
        back = operator.itemgetter(*sorted(range(len(order)), key=order.__getitem__))
        return lambda t: list(back(read_grouped(t)))

    def writer(self, batch: Batch) -> Callable[[list[Any], float | None], None]:
        """``(values, t) -> self.set(batch, values, t)``, with its arrays made once (as
        :meth:`reader`); values converted as by :meth:`set` (float, int, bool)."""
        import ctypes

        from fmpy.fmi2 import fmi2Boolean, fmi2Integer, fmi2Real, fmi2ValueReference

        functions = self._fmi_functions()
        types = {"Real": (fmi2Real, float), "Integer": (fmi2Integer, int),
                 "Boolean": (fmi2Boolean, bool)}
        if functions is None or not batch.groups or any(k not in types for k in batch.groups):
            return lambda values, t: self.set(batch, values, t)
        calls = []
        for kind, (vrs, pos) in batch.groups.items():
            name = f"fmi2Set{kind}"
            n = len(vrs)
            ctype, convert = types[kind]
            calls.append((name, functions[name], (fmi2ValueReference * n)(*vrs),
                          ctypes.c_size_t(n), (ctype * n)(), pos, convert))
        component = self._component()
        checked = self._checked

        if len(calls) == 1 and len(calls[0][5]) == 1:  # one scalar (a connection): no loop
            name, fn, vr, n, buf, (p,), convert = calls[0]

            def write_one(values, t):
                buf[0] = convert(values[p])
                checked(name, t, fn, component, vr, n, buf)
            return write_one

        def write(values, t):
            for name, fn, vr, n, buf, pos, convert in calls:
                buf[:] = [convert(values[p]) for p in pos]
                checked(name, t, fn, component, vr, n, buf)
        return write

    def stepper(self, h: float) -> Callable[[float], None]:
        """``t -> self.do_step(t, h)`` through the FMU's C function (as :meth:`reader`)."""
        from fmpy.fmi2 import fmi2True

        functions = self._fmi_functions()
        if functions is None:
            return lambda t: self.do_step(t, h)
        fn, component, h = functions["fmi2DoStep"], self._component(), float(h)
        checked = self._checked

        def step(t):
            checked("fmi2DoStep", t, fn, component, t, h, fmi2True)
        return step

    def close(self) -> None:
        """End the instance as FMI 2.0 allows after its last status; never raises.

        After fmi2Fatal no function may be called any more (the instance is left as it is;
        freeing a pythonfmu FMU then corrupts the interpreter's heap); after
        fmi2Error only fmi2FreeInstance; otherwise fmi2Terminate and fmi2FreeInstance. FMPy's
        freeInstance also unloads the shared library.
        """
        if self.failed is not None and self.failed >= FMI2_FATAL:
            self._instantiated = self._loaded = False  # the library stays loaded
        if self._loaded and not self._instantiated:
            try:
                self.slave.freeLibrary()
            except Exception:
                pass
            self._loaded = False
        if self._instantiated:
            if self.initialized and (self.failed is None or self.failed < FMI2_ERROR):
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


_PROCESS_LOGGER: list[Any] = []  # callbacks FMPy's log proxy may point at after a run


def reset_fmpy_log_proxy() -> None:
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
