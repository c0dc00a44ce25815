"""One run of a study in this process: what each Dask task does on its worker."""
from __future__ import annotations

import hashlib
import math
import os
import tempfile
import threading
import time as _time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

from ..engine.algorithms import sample_offsets
from ..scenarios.binding import Plan, bind
from ..scenarios.schema import FmuSpec, Scenario
from .aggregation import classify, flatten_metrics
from .expansion import RunSpec
from .records import one_line
from .schema import Divergence

__all__ = ["RunTask", "RunTimeout", "y_stats", "execute_run", "dask_execute", "probe"]


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run, FMU files aside (they travel as bytes).

    ``scenario`` has the run's start values applied; its FMU paths are replaced on the worker by
    the local copies of the files whose sha256 are ``fmu_sha``.
    """

    spec: RunSpec
    scenario: Scenario
    engine: str
    timeout: float
    divergence: Divergence
    fmu_sha: tuple[tuple[str, str], ...]  # (instance, sha256)


class RunTimeout(KeyboardInterrupt):
    """Raised from the master's progress callback: the master stops the run as interrupted."""


class _Deadline:
    """Progress callback of :func:`cosim.engine.run.run` that stops a run after ``seconds``."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.t_end = _time.perf_counter() + seconds
        self.fired = False

    def __call__(self, k: int, n: int) -> None:
        if _time.perf_counter() > self.t_end:
            self.fired = True
            raise RunTimeout(f"timeout after {self.seconds:g} s")


def y_stats(summary: Mapping[str, Any]) -> dict[str, Any] | None:
    """``{"max_abs_y": float | None, "finite": bool}`` over the whole run (commissioning
    included), from the run's summary (``max_abs_y``, computed while the rows streamed); None
    when the summary has no such figure (``y`` not recorded)."""
    if "max_abs_y" in summary:
        m = summary["max_abs_y"]
    elif "max_abs_y" in (summary.get("metrics") or {}):
        m = summary["metrics"]["max_abs_y"]
    else:
        return None
    if m is None:
        return {"max_abs_y": None, "finite": True}
    m = float(m)
    return {"max_abs_y": m if math.isfinite(m) else None, "finite": math.isfinite(m)}


def summary_columns_only(plan: Plan) -> Plan:
    """``plan`` recording only the columns its summary is computed from (the ``[metrics]``
    columns y, y_d, u); the same values in them (reading an FMU's output changes nothing)."""
    ms = plan.scenario.metrics
    keep = {ms.y, ms.y_d, ms.u}
    return replace(plan, record=tuple((c, r) for c, r in plan.record if c in keep))


def execute_run(task: RunTask, work_dir: Path | None = None) -> dict[str, Any]:
    """Run one co-simulation of a study in this process; never raises for a failing run.

    Returns the run's record (the line of ``runs.jsonl``) with the full ``summary`` of
    :func:`cosim.engine.run.run` under ``"summary"``. ``work_dir`` receives ``result.csv`` and
    ``summary.json`` (default: a temporary directory, removed afterwards).
    """
    from ..engine.run import run

    t0, cpu0 = _time.perf_counter(), _time.process_time()
    spec = task.spec
    rec: dict[str, Any] = {
        "run_id": spec.run_id, "index": spec.index, "sample": spec.sample,
        "grid_index": list(spec.grid_index), "values": dict(spec.values),
        "controller": spec.controller, "status": "error", "message": None,
        "failed_instance": None, "steps_completed": 0,
        "steps": task.scenario.n_steps, "wall_time_s": None, "cpu_time_s": None,
        "worker": f"{os.uname().nodename}:{os.getpid()}", "metrics": {}, "summary": None,
    }
    tmp = None
    try:
        if work_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix=f"nfbc-run-{spec.run_id}-")
            work_dir = Path(tmp.name)
        algorithm = "jacobi" if task.engine == "libcosim" else None
        plan = bind(task.scenario, algorithm)
        full_offsets = None
        if tmp is not None:
            # result.csv is not kept: record only the columns the summary reads (reading and
            # writing the others cost about 15 % of an envelope run's CPU); the summary still
            # says how every recorded column of the scenario is offset, as `nfbc run` writes it
            full_offsets = sample_offsets(plan)
            plan = summary_columns_only(plan)
        deadline = _Deadline(task.timeout)
        outcome, summary = run(plan, work_dir, engine=task.engine, progress=deadline)
        if full_offsets is not None:
            summary["sample_offsets"] = full_offsets
        metrics = summary.get("metrics") or {}
        stats = y_stats(summary)
        status, message = classify(outcome.status, outcome.message, deadline.fired, metrics,
                                   stats, task.divergence)
        if status == "timeout":
            message = (f"no result within {task.timeout:g} s (stopped after "
                       f"{outcome.steps_completed} of {task.scenario.n_steps} steps)")
        rec.update(status=status, message=message, failed_instance=outcome.failed_instance,
                   steps_completed=outcome.steps_completed,
                   metrics={**flatten_metrics(metrics),
                            "max_abs_y": (stats or {}).get("max_abs_y"),   # whole run
                            "real_time_factor": summary.get("real_time_factor")},
                   summary=summary)
    except Exception as exc:  # setup failures (bind, unwritable temp dir ...) are the run's
        rec.update(status="error", message=one_line(f"{type(exc).__name__}: {exc}"))
    finally:
        if tmp is not None:
            tmp.cleanup()
    rec["wall_time_s"] = _time.perf_counter() - t0
    rec["cpu_time_s"] = _time.process_time() - cpu0  # this worker process, all its threads
    return rec


def _fmu_cache_dir() -> Path:
    """This worker's FMU cache: inside the Dask worker's local directory (removed with it)."""
    try:
        from distributed import get_worker

        base = Path(get_worker().local_directory)
    except (ImportError, ValueError):
        base = Path(tempfile.gettempdir()) / f"nfbc-sweep-{os.getpid()}"
    return base / "nfbc-fmus"


def _materialise(blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict[str, Path]:
    """Write each FMU (sha256 -> bytes) once into the worker's cache; sha256 -> local path."""
    out = {}
    for sha, data in blobs.items():
        path = _fmu_cache_dir() / sha / names[sha]
        if not path.is_file():
            if hashlib.sha256(data).hexdigest() != sha:
                raise RuntimeError(f"FMU bytes do not match their sha256 {sha[:12]}")
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            tmp.replace(path)
        out[sha] = path
    return out


_RUN_LOCK = threading.Lock()


def dask_execute(task: RunTask, blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict:
    """The Dask task: FMU bytes to local files, then :func:`execute_run`.

    One run per process at a time, even on a worker with several threads: pythonfmu FMUs share
    the process's interpreter and module cache.
    """
    with _RUN_LOCK:
        return _execute_shipped(task, blobs, names)


def _execute_shipped(task: RunTask, blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict:
    try:
        local = _materialise({sha: blobs[sha] for _, sha in task.fmu_sha}, names)
        fmus = tuple(FmuSpec(f.name, local[dict(task.fmu_sha)[f.name]])
                     for f in task.scenario.fmus)
        task = replace(task, scenario=replace(task.scenario, fmus=fmus))
    except Exception as exc:
        return {"run_id": task.spec.run_id, "status": "error",
                "message": one_line(f"FMU files: {type(exc).__name__}: {exc}")}
    return execute_run(task)


def probe() -> dict[str, Any]:
    """Run on a worker before the study: can it import what the runs need?"""
    import fmpy  # noqa: F401

    from ..engine import run  # noqa: F401

    return {"pid": os.getpid(), "fmpy": fmpy.__version__}
