"""Running a study on ``dask.distributed``: the client, the tasks, timeouts, progress."""
from __future__ import annotations

import math
import os
import sys
import time as _time
from pathlib import Path
from typing import Any, Callable

from .expansion import RunSpec
from .outputs import Outputs, snapshot_fmus
from .prepare import anchor_fmu_path, base_scenario, prepare
from .records import one_line, sha256_bytes
from .schema import Study, StudyError
from .worker import dask_execute, probe

__all__ = ["run_study"]

# tqdm's own format: "<study>:  40%|####      | 8/20 runs done, failed=1 [00:12<00:18]"
_BAR_FORMAT = ("{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} runs done{postfix} "
               "[{elapsed}<{remaining}]")


def _connect(scheduler: str | None, workers: int | None, dashboard_address: str):
    """A Client on ``scheduler``, or on a new LocalCluster of one process per worker."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise StudyError(f"cannot connect to the Dask scheduler {scheduler}: "
                             f"{one_line(exc)}") from None
        return client, None
    n = workers if workers is not None else (os.cpu_count() or 1)
    # a run that kills its worker is retried once on another, then recorded as crashed; run
    # failures are in the records, the workers' own log lines (heartbeats failing while the
    # cluster shuts down) would only clutter the output
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=dashboard_address,
                               silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def _dashboard(client: Any) -> str | None:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return None
    try:
        return client.dashboard_link
    except Exception:
        return None


def run_study(study: Study, out_dir: Path, *, root: Path | None = None,
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              stop_time: float | None = None, progress: bool = True, figures: bool = True,
              dashboard_address: str = ":8787", hard_grace: float = 60.0,
              log: Callable[[str], None] | None = None) -> dict:
    """Run every (remaining) run of ``study`` on Dask; write ``out_dir``; return the aggregate.

    Parameters
    ----------
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:port``); default: a ``LocalCluster``
        of ``workers`` processes (default: one per core), one thread each (pythonfmu FMUs share
        one interpreter per process: one co-simulation per process at a time).
    resume : bool
        Skip the runs already in ``out_dir/runs.jsonl`` (the study must be the same, see
        :class:`Outputs`).
    hard_grace : float
        [s] A run still unfinished ``2 timeout + hard_grace`` after it was first seen
        processing is cancelled and its worker restarted (it is stuck inside one FMU call).

    A KeyboardInterrupt (Ctrl-C, SIGTERM in the CLI) stops the study: the finished runs stay in
    ``out_dir``, study.json says ``"complete": false``, and the interrupt is re-raised.
    """
    say = log or (lambda s: None)
    base = snapshot_fmus(out_dir, base_scenario(study, root, stop_time), resume, say)
    anchor = anchor_fmu_path(study, root)
    if anchor is not None:   # the study's own copy, like the base scenario's FMUs
        data = anchor.read_bytes()
        dest = Path(out_dir) / "fmus" / sha256_bytes(data)[:16] / anchor.name
        if not dest.is_file():
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
        anchor = dest
    prep = prepare(study, base, anchor)
    outputs = Outputs(prep, out_dir, resume)
    pending = [r for r in prep.runs if r.run_id not in outputs.records]
    failed = sum(1 for r in outputs.records.values() if r["status"] != "ok")
    say(f"{study.name}: {len(prep.runs)} runs, {len(outputs.records)} already done, "
        f"{len(pending)} to run")
    extra: dict[str, Any] = {"scheduler": scheduler, "workers": None, "dashboard": None,
                             "wall_time_s": None}
    if not pending:
        return outputs.finish(figures, extra)

    from distributed import wait

    t_start = _time.perf_counter()
    client = cluster = None
    bar = None
    futures: dict[Any, RunSpec] = {}

    def record(rec: dict) -> None:
        nonlocal failed
        outputs.record(rec)
        if bar is not None:
            failed += rec["status"] != "ok"
            bar.set_postfix(failed=failed, refresh=False)
            bar.update(1)

    interrupted = False
    try:
        client, cluster = _connect(scheduler, workers, dashboard_address)
        client.wait_for_workers(1, timeout=120)
        info = client.scheduler_info(n_workers=-1)["workers"]
        n_workers = len(info)
        extra.update(workers=n_workers, dashboard=_dashboard(client),
                     scheduler=client.scheduler.address)
        say(f"scheduler {client.scheduler.address}, {n_workers} workers; dashboard: "
            f"{extra['dashboard'] or 'not available (install bokeh)'}")
        if any(w.get("nthreads", 1) > 1 for w in info.values()):
            say("note: some workers have several threads; each worker process runs one "
                "co-simulation at a time (start workers with --nthreads 1)")
        try:
            client.submit(probe, pure=False).result(timeout=120)
        except Exception as exc:
            raise StudyError(f"a Dask worker cannot run the study (is nfbc installed on the "
                             f"workers?): {one_line(f'{type(exc).__name__}: {exc}')}") from None
        # the FMUs travel as bytes, replicated to every worker, cached there by sha256
        blobs = client.scatter({sha: p.read_bytes() for sha, p in prep.fmu_files.items()},
                               broadcast=True, hash=False)
        names = {sha: p.name for sha, p in prep.fmu_files.items()}
        token = os.urandom(4).hex()
        for spec in pending:
            f = client.submit(dask_execute, prep.task(spec), blobs, names,
                              key=f"nfbc-run-{spec.run_id}-{token}", pure=False, retries=0)
            futures[f] = spec
        if progress:
            try:
                from tqdm import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                bar = tqdm(total=len(prep.runs), initial=len(outputs.records), desc=study.name,
                           unit="run", file=sys.stderr, dynamic_ncols=True, mininterval=0.5,
                           smoothing=0.1, bar_format=_BAR_FORMAT, postfix={"failed": failed})
        first_seen: dict[str, float] = {}
        hard = 2.0 * study.timeout + hard_grace
        while futures:
            try:
                done = wait(list(futures), timeout=1.0, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                done = set()
            for f in done:
                record(_collect(f, futures.pop(f)))
            if futures and math.isfinite(hard):
                _hard_timeouts(client, futures, first_seen, hard, record)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            try:
                if futures:
                    client.cancel(list(futures))
            except Exception:
                pass
            client.close()
        if cluster is not None:
            cluster.close()
        extra["wall_time_s"] = _time.perf_counter() - t_start
        extra["interrupted"] = interrupted
        agg = outputs.finish(figures and not interrupted, extra)
    return agg


def _collect(f: Any, spec: RunSpec) -> dict:
    """A finished future's record; a task that raised (its worker died) becomes ``crashed``."""
    base = {"run_id": spec.run_id, "index": spec.index, "sample": spec.sample,
            "controller": spec.controller,
            "grid_index": list(spec.grid_index), "values": dict(spec.values),
            "failed_instance": None, "steps_completed": None, "steps": None,
            "wall_time_s": None, "cpu_time_s": None, "worker": None, "metrics": {}}
    if f.status == "finished":
        rec = f.result()
        if "index" not in rec:  # dask_execute's short error record
            rec = {**base, **rec}
        return rec
    try:
        exc = f.exception()
    except Exception as e:  # cancelled by someone else
        exc = e
    return {**base, "status": "crashed", "message": one_line(f"{type(exc).__name__}: {exc}")}


def _hard_timeouts(client: Any, futures: dict, first_seen: dict[str, float], hard: float,
                   record: Callable[[dict], None]) -> None:
    """Cancel runs stuck for longer than ``hard`` seconds and restart their workers."""
    now = _time.monotonic()
    try:
        processing = client.processing()
    except Exception:
        return
    by_key = {f.key: f for f in futures}
    stuck_workers = set()
    for worker, keys in processing.items():
        for key in keys:
            if key not in by_key:
                continue
            t = first_seen.setdefault(key, now)
            if now - t > hard:
                f = by_key[key]
                spec = futures.pop(f)
                client.cancel([f])
                rec = _collect(f, spec)
                rec.update(status="timeout", worker=worker,
                           message=f"no result within {hard:g} s (stuck inside an FMU call; "
                                   "the run was cancelled and its worker restarted)")
                record(rec)
                stuck_workers.add(worker)
    if stuck_workers:
        for w in stuck_workers:
            for key in processing.get(w, ()):
                first_seen.pop(key, None)
        try:
            client.restart_workers(list(stuck_workers), raise_for_error=False)
        except Exception:
            pass
