"""The FMPy engine: a fixed-step co-simulation master on FMPy's FMI 2.0 API.

Split as in libcosim: *execution* (:class:`cosim.engine.instance.FmuInstance`, one FMU2Slave with
its logger), *algorithm* (:mod:`cosim.engine.algorithms`: Gauss-Seidel, Jacobi), *observer*
(:class:`cosim.engine.recorder.CsvRecorder`) and *manipulator* (timed parameter events of the
:class:`cosim.scenarios.binding.Plan`), driven by :func:`run_fmpy`. :func:`cosim.engine.run.run` drives
this engine or the libcosim one (:mod:`cosim.engine.libcosim_engine`) and writes ``result.csv`` and
``summary.json``.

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
The order is the scenario's ``order`` or derived from the connections (cosim.scenarios.binding.bind): an
FMU whose output is discrete (sampled) or may feed through from its inputs steps before the FMUs
it feeds; one whose output is continuous and declared free of input dependencies (a plant), or
that has no inputs, steps after them, so that they read its value of ``t_k``.

Jacobi (as libcosim). At ``t_k``, after the events: read every connected output, set every input,
read the row, then every FMU steps. Each FMU sees the others' outputs of ``t_k``, so a controller's
``u`` reaches the plant one step later than with Gauss-Seidel. The row of ``t_k`` then holds a
sampled (discrete-output) FMU's values of its sample ``t_(k-1)`` beside the plant's of ``t_k``;
:func:`cosim.engine.algorithms.sample_offsets` says so per column (``summary.json``: ``sample_offsets``), and the summary's
metrics pair the values of the same sample (cosim.engine.metrics.pair_samples).

Events: at the first grid point ``t_k >= t_event``, before the transfers of ``t_k``; the row at
``t_k`` shows the new value.

Failure: an FMU returning fmi2Discard, fmi2Error or fmi2Fatal stops the run; the rows computed so
far stay in ``result.csv``, the FMU's logged message is reported and the status is ``error``.
"""
from __future__ import annotations

from typing import Any

from ..scenarios.binding import Plan, VarRef
from .algorithms import (early_readers, gauss_seidel_step, post_step_readers, read_row,
                         transfer_into, transfer_jacobi, wiring)
from .base import Progress, RunFailure, RunOutcome, one_line
from .instance import Batch, FmuInstance, LogRouter, reset_fmpy_log_proxy

__all__ = ["run_fmpy"]


def run_fmpy(plan: Plan, recorder: Any, progress: Progress | None = None) -> RunOutcome:
    """Execute ``plan`` with the FMPy master, writing rows to ``recorder``."""
    sc = plan.scenario
    n, h, t0 = sc.n_steps, sc.step, sc.start_time
    outcome = RunOutcome()
    router = LogRouter(outcome.messages)
    w = wiring(plan)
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
            raise RunFailure(f.name, "load", None, None, one_line(exc)) from None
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
            fmus[name].set(Batch([r for r, _ in items]), [v for _, v in items], t0)
        for name in order:
            fmus[name].call("fmi2EnterInitializationMode", t0,
                            fmus[name].slave.enterInitializationMode)
        for _sweep in range(len(order)):
            if plan.algorithm == "jacobi":
                transfer_jacobi(fmus, w, t0)
            else:
                for name in order:
                    transfer_into(fmus, w, name, t0)
        for name in order:
            fmus[name].call("fmi2ExitInitializationMode", t0,
                            fmus[name].slave.exitInitializationMode)
            fmus[name].initialized = True

        if plan.algorithm == "jacobi":
            def step(t):
                transfer_jacobi(fmus, w, t)
                recorder.write_row(t, read_row(fmus, w, t))
                for name in order:
                    fmus[name].do_step(t, h)
        else:
            post = post_step_readers(plan)
            step = gauss_seidel_step(fmus, w, order, post, h, recorder,
                                      early_readers(plan, w, post))
        for k in range(n):
            t = t0 + k * h
            if k in events_at:
                for ev in events_at[k]:
                    fmus[ev.target.instance].set(Batch([ev.target]), [ev.value], t)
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
            reset_fmpy_log_proxy()
    return outcome
