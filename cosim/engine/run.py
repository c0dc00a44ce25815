"""The run driver: a plan, an engine, ``result.csv``, ``summary.json`` and ``messages.log``.

:func:`run` executes a :class:`cosim.scenarios.binding.Plan` with the FMPy engine
(:mod:`cosim.engine.fmpy_engine`) or the libcosim engine (:mod:`cosim.engine.libcosim_engine`),
rows streaming to the recorder (:mod:`cosim.engine.recorder`); :func:`summarise` makes the content
of ``summary.json`` from the recorder's columns and the outcome.
"""
from __future__ import annotations

import platform
import time as _time
from pathlib import Path
from typing import Any

from ..scenarios.binding import Plan
from ..scenarios.schema import ScenarioError
from .algorithms import sample_offsets
from .base import Progress, RunOutcome, status_label, write_messages

__all__ = ["run", "summarise"]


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

    ``max_abs_y`` is the largest finite ``|y|`` (the ``[metrics]`` y column) over every row of
    the run, commissioning included (None without one), ``y_finite`` whether every y is finite.
    The columns come from the recorder's memory (kept as the rows streamed), never from
    ``result.csv``. ``metrics`` are :func:`cosim.engine.metrics.tracking_metrics` of the columns named in the scenario's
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
    max_abs_y, y_finite = None, True
    if y is not None and y.size:
        fin = np.isfinite(y)
        y_finite = bool(fin.all())
        max_abs_y = float(np.max(np.abs(y[fin]))) if fin.any() else None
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
        "max_abs_y": max_abs_y,
        "y_finite": y_finite,
        "sample_offsets": offsets,
        "wall_time_s": wall_time,
        "simulated_s": simulated,
        "real_time_factor": (simulated / wall_time) if wall_time > 0 else None,
        "versions": _versions(),
        "fmus": {name: {"path": m.path, "sha256": m.sha256, "model_name": m.md.modelName,
                        "guid": m.md.guid, "generation_tool": m.md.generationTool}
                 for name, m in plan.models.items()},
        "fmu_messages": [
            {"instance": i, "status": status_label(s), "text": txt}
            for i, s, _c, txt in outcome.messages if s >= 1
        ][-20:],
    }


def run(plan: Plan, out_dir: Path, engine: str = "fmpy", progress: Progress | None = None,
        flush_every: int = 100) -> tuple[RunOutcome, dict[str, Any]]:
    """Run ``plan`` with ``engine``; write ``out_dir/result.csv`` and ``out_dir/summary.json``."""
    from .recorder import CsvRecorder, write_summary

    if engine == "libcosim":
        from .libcosim_engine import check_plan

        check_plan(plan)
    elif engine != "fmpy":
        raise ScenarioError(f"unknown engine {engine!r} (fmpy or libcosim)")
    out_dir = Path(out_dir)
    (out_dir / "messages.log").unlink(missing_ok=True)  # a previous run's
    t_wall = _time.perf_counter()
    # rows go to disk as they stream; the summary's columns (time, y, y_d, u: 32 bytes per row)
    # are kept as they pass, so the summary never reads result.csv back
    ms = plan.scenario.metrics
    with CsvRecorder(out_dir, plan.columns, flush_every=flush_every,
                     keep=("time", ms.y, ms.y_d, ms.u)) as rec:
        if engine == "fmpy":
            from .fmpy_engine import run_fmpy

            outcome = run_fmpy(plan, rec, progress)
        else:
            from .libcosim_engine import run_libcosim

            outcome = run_libcosim(plan, rec, progress)
        wall = _time.perf_counter() - t_wall
    summary = summarise(plan, rec, outcome, engine, wall)
    write_summary(out_dir, summary)
    write_messages(out_dir, outcome.messages)
    return outcome, summary
