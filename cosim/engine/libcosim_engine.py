"""The same :class:`cosim.scenarios.binding.Plan` run through libcosim (libcosimpy), Jacobi-style.

libcosim's fixed-step algorithm steps every FMU from ``t_k`` on the others' outputs of ``t_k``
and transfers outputs to inputs after the step, which is exactly :mod:`cosim.engine.fmpy_engine`'s Jacobi
ordering; the rows written here are the same as that engine's (same CSV, same summary).

Mapping onto libcosimpy:

- execution: ``cosim_execution_create(start_ns, step_ns)``; libcosim counts time in integer
  nanoseconds, so ``start_time`` and ``step`` must be whole nanoseconds. ``from_step_size`` fixes
  the start at 0, so a non-zero (e.g. negative) start time goes through the C function directly;
- FMUs: ``CosimLocalSlave`` + ``add_local_slave``; start values with ``*_initial_value``;
  connections with ``connect_*_variables`` (value references from the model description);
- manipulator: an override manipulator; an event due at ``t_k`` is set before the step from
  ``t_k`` and stays in force (libcosim re-applies overrides every step);
- observer: a last-value observer read after every step gives row ``k+1``; row 0 (the values after
  initialisation) comes from a time-series observer, stopped once it has been read.

Differences from reading the observers naively, handled here so that the rows match the FMPy
engine: (a) libcosim's observers report an input's value *used during* the previous step, whereas
a row holds the input in force over ``[t_k, t_(k+1))``; recorded connected inputs are therefore
taken from their source output in the same row; (b) an override set at ``t_k`` is only visible to
the observer after the next step, so a variable changed by an event shows the new value from the
row of ``t_k`` on, as in the FMPy engine; (c) libcosimpy's ``time_series_*_samples`` drops the
last sample whenever ``from_step = 0`` (it counts step number 0 as padding), which is why row 0 is
read with ``sample_count = 2``.
"""
from __future__ import annotations

import ctypes
import os
import re
import sys
import tempfile
from contextlib import contextmanager
from typing import Any, Iterator

from ..scenarios.binding import Plan, VarRef
from ..scenarios.schema import ScenarioError
from .base import Progress, RunFailure, RunOutcome, one_line
from .instance import release_loaded_libraries

__all__ = ["check_plan", "run_libcosim"]


def _ns(x: float, what: str) -> int:
    n = round(x * 1e9)
    if abs(x * 1e9 - n) > 1e-3:
        raise ScenarioError(f"libcosim counts time in nanoseconds; {what} = {x!r} s is not a whole "
                            "number of nanoseconds")
    return int(n)


def _execution(start_ns: int, step_ns: int):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy._internal import libcosimc, wrap_function

    if start_ns == 0:
        return CosimExecution.from_step_size(step_ns)
    create = wrap_function(lib=libcosimc(), funcname="cosim_execution_create",
                           argtypes=[ctypes.c_int64, ctypes.c_int64],
                           restype=ctypes.POINTER(CosimExecution))
    ptr = create(start_ns, step_ns)
    if not ptr:
        raise RunFailure(None, "cosim_execution_create", None, None, _last_error())
    # libcosimpy only builds executions with start time 0 through its public class methods;
    # its constructor checks a private key, which is name-mangled on the class.
    return CosimExecution(CosimExecution._CosimExecution__create_key, ptr)


_LOG_LINE = re.compile(r"^\[[^\]]*\] \[[^\]]*\] \[(\w+)\]\s*(.*)$")
_FMI_MSG = re.compile(r"^\[FMI status=(\w+), category=([^\]]*)\]\s*(.*)$", re.S)
_LEVELS = {"trace": 0, "debug": 0, "info": 0, "warning": 1, "error": 3, "fatal": 4}
_FMI_LEVELS = {"ok": 0, "warning": 1, "discard": 2, "error": 3, "fatal": 4, "pending": 5}


@contextmanager
def _log_captured() -> Iterator[list[tuple[str, int, str, str]]]:
    """Capture libcosim's log (written by its C++ console logger to standard output, file
    descriptor 1) as parsed messages.

    libcosimpy offers no log callback; FMU messages only reach that console logger.
    """
    messages: list[tuple[str, int, str, str]] = []
    fd = 1
    sys.stdout.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            yield messages
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode("utf-8", "replace")
            entries: list[list[str]] = []
            for line in text.splitlines():
                m = _LOG_LINE.match(line)
                if m:
                    entries.append([m.group(1), m.group(2)])
                elif entries:
                    entries[-1][1] += "\n" + line
                elif line.strip():
                    entries.append(["warning", line])
            for level, msg in entries:
                fm = _FMI_MSG.match(msg)
                if fm:
                    messages.append(("fmu", _FMI_LEVELS.get(fm.group(1), 3), fm.group(2),
                                     fm.group(3)))
                else:
                    messages.append(("libcosim", _LEVELS.get(level, 1), "", msg))


def _last_error() -> str:
    from libcosimpy._internal import get_last_error_message

    try:
        return one_line(get_last_error_message())
    except Exception:
        return ""


def check_plan(plan: Plan) -> None:
    """Raise :class:`ScenarioError` if ``plan`` cannot run on libcosim."""
    if plan.algorithm != "jacobi":
        raise ScenarioError("the libcosim engine steps Jacobi-style; use --algorithm jacobi")
    _ns(plan.scenario.step, "step")
    _ns(plan.scenario.start_time, "start_time")
    if plan.scenario.faults:
        raise ScenarioError("sensor faults ([[faults]]) are injected by the fmpy engine only")
    for _c, r in plan.record:
        if r.type not in ("Real", "Integer", "Enumeration"):
            raise ScenarioError(f"the libcosim engine records only Real and Integer variables, "
                                f"not {r.type} '{r.qualified}'")


def run_libcosim(plan: Plan, recorder: Any, progress: Progress | None = None) -> RunOutcome:
    """Execute ``plan`` with libcosim, writing rows to ``recorder``.

    libcosim's log (FMU messages included) is captured from stdout for the run and returned in
    the outcome's messages; the FMU's last error message is appended to the failure report.
    """
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level

    check_plan(plan)
    log_output_level(CosimLogLevel.WARNING)
    with _log_captured() as log:
        outcome = _run(plan, recorder, progress)
    outcome.messages.extend(log)
    if outcome.status == "error":
        said = [m for m in log if m[0] == "fmu" and m[1] >= 2]
        if said:
            outcome.message += f" (FMU message: {one_line(said[-1][3])})"
    return outcome


def _run(plan: Plan, recorder: Any, progress: Progress | None) -> RunOutcome:
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    sc = plan.scenario
    n, h, t0 = sc.n_steps, sc.step, sc.start_time
    step_ns, start_ns = _ns(h, "step"), _ns(t0, "start_time")
    outcome = RunOutcome()
    keep: list[Any] = []  # libcosimpy objects must outlive the execution's use of them
    ex = None
    try:
        ex = _execution(start_ns, step_ns)
        idx: dict[str, int] = {}
        for f in sc.fmus:
            slave = CosimLocalSlave(fmu_path=str(plan.models[f.name].path), instance_name=f.name)
            keep.append(slave)
            i = ex.add_local_slave(slave)
            if i < 0:
                raise RunFailure(f.name, "load", None, None, _last_error())
            idx[f.name] = i

        connect = {"Real": ex.connect_real_variables, "Integer": ex.connect_integer_variables,
                   "Enumeration": ex.connect_integer_variables,
                   "Boolean": ex.connect_boolean_variables}
        for a, b in plan.connections:
            if connect[a.type](idx[a.instance], a.vr, idx[b.instance], b.vr) != 0:
                raise RunFailure(b.instance, f"connect {a.qualified} -> {b.qualified}", None,
                                 None, _last_error())
        initial = {"Real": ex.real_initial_value, "Integer": ex.integer_initial_value,
                   "Enumeration": ex.integer_initial_value, "Boolean": ex.boolean_initial_value,
                   "String": ex.string_initial_value}
        for r, v in plan.start:
            if not initial[r.type](idx[r.instance], r.vr, v):
                raise RunFailure(r.instance, f"initial value {r.qualified}", None, t0,
                                 _last_error())

        manip = CosimManipulator.create_override()
        keep.append(manip)
        ex.add_manipulator(manip)
        last = CosimObserver.create_last_value()
        series = CosimObserver.create_time_series()
        keep += [last, series]
        ex.add_observer(last)
        ex.add_observer(series)

        # what a row is made of: per column, the variable to read (an input's source) or override
        source_of = {(b.instance, b.name): a for a, b in plan.connections}
        reads: list[VarRef] = []
        col_read: list[int] = []
        for _c, r in plan.record:
            src = source_of.get((r.instance, r.name), r)
            if src not in reads:
                reads.append(src)
            col_read.append(reads.index(src))
        groups: dict[tuple[str, str], tuple[list[int], list[int]]] = {}
        for j, r in enumerate(reads):
            kind = "Real" if r.type == "Real" else "Integer"
            vrs, pos = groups.setdefault((r.instance, kind), ([], []))
            vrs.append(r.vr)
            pos.append(j)
        for r in reads:
            vt = CosimVariableType.REAL if r.type == "Real" else CosimVariableType.INTEGER
            series.start_time_series(idx[r.instance], r.vr, vt)
        override: dict[tuple[str, str], Any] = {}
        events_at: dict[int, list] = {}
        for ev in plan.events:
            events_at.setdefault(ev.k, []).append(ev)

        def row(values: list[Any]) -> list[Any]:
            out = []
            for (_c, r), j in zip(plan.record, col_read):
                key = (r.instance, r.name)
                out.append(override[key] if key in override else values[j])
            return out

        def read_last() -> list[Any]:
            values: list[Any] = [None] * len(reads)
            for (inst, kind), (vrs, pos) in groups.items():
                get = last.last_real_values if kind == "Real" else last.last_integer_values
                for p, v in zip(pos, get(idx[inst], vrs)):
                    values[p] = v
            return values

        def read_first() -> list[Any]:
            values: list[Any] = [None] * len(reads)
            for j, r in enumerate(reads):
                get = (series.time_series_real_samples if r.type == "Real"
                       else series.time_series_integer_samples)
                _t, steps, vals = get(idx[r.instance], r.vr, from_step=0, sample_count=2)
                if not steps or steps[0] != 0:
                    raise RunFailure(r.instance, "observe", None, t0,
                                     f"no initial sample of {r.qualified}")
                values[j] = vals[0]
            for r in reads:
                vt = CosimVariableType.REAL if r.type == "Real" else CosimVariableType.INTEGER
                series.stop_time_series(idx[r.instance], r.vr, vt)
            return values

        for k in range(n):
            t = t0 + k * h
            for ev in events_at.get(k, ()):
                r = ev.target
                if r.type == "Real":
                    ok = manip.slave_real_values(idx[r.instance], [r.vr], [float(ev.value)])
                elif r.type == "Boolean":
                    ok = manip.slave_boolean_values(idx[r.instance], [r.vr], [bool(ev.value)])
                else:
                    ok = manip.slave_integer_values(idx[r.instance], [r.vr], [int(ev.value)])
                if not ok:
                    raise RunFailure(r.instance, f"override {r.qualified}", None, t,
                                     _last_error())
                override[(r.instance, r.name)] = ev.value
            if k > 0:
                recorder.write_row(t, row(read_last()))
            ok = ex.step()
            if k == 0:
                try:
                    recorder.write_row(t, row(read_first()))
                except (RunFailure, AssertionError):
                    if ok:
                        raise
            if not ok:
                msg = _last_error()
                culprit = next((name for name in idx if f"{name}:" in msg), None)
                raise RunFailure(culprit, "step", None, t, msg)
            outcome.steps_completed = k + 1
            if progress is not None:
                progress(k + 1, n)
    except (RunFailure, KeyboardInterrupt) as exc:
        outcome.end(exc, n)
    finally:
        del ex
        keep.clear()
        release_loaded_libraries(plan.models[f.name].model_identifier for f in sc.fmus)
    return outcome
