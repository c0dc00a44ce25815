"""Run one scenario with several controller FMUs and compare them (``nfbc compare``).

The controllers (``nfbc``, ``pid``, ``exact``) and how a scenario is rewritten for each are in
:mod:`cosim.scenarios.controllers` (the ``exact`` baseline is told the plant). For each controller
the rewritten scenario runs as ``nfbc run`` would (cosim.engine.run.run), into
``DIR/<controller>/result.csv`` and ``summary.json``.

``DIR/comparison.csv`` and ``DIR/comparison.md`` tabulate, per controller, the metrics of
:mod:`cosim.engine.metrics` recomputed from each ``result.csv`` (the scenario's [metrics] columns and
window): RMS and max of ``e = y - y_d``, the same over the last 20 s, max ``|u|``, chatter (RMS of
``u_k - u_(k-1)``), the recovery time after each event, and the wall time.
``DIR/comparison.png`` overlays ``y`` (with ``y_d``), ``y - y_d`` and ``u`` of all controllers.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Callable

from .scenarios.binding import bind
from .scenarios.controllers import CONTROLLERS, INSTANCE, for_controller
from .scenarios.schema import PROJECT_ROOT, Scenario, ScenarioError

__all__ = ["compare"]


def _metrics(run_dir: Path, plan) -> dict[str, Any]:
    """Tracking metrics recomputed from ``result.csv`` (cosim.engine.metrics, the scenario's window),
    ``y``, ``y_d`` and ``u`` paired by sample (cosim.engine.algorithms.sample_offsets)."""
    import numpy as np

    from .engine import metrics as M
    from .engine.algorithms import sample_offsets

    sc, plan_events = plan.scenario, plan.events

    data = _read(run_dir)
    names = data.dtype.names or ()
    ms = sc.metrics
    if data.size == 0 or not {ms.y, ms.y_d, ms.u} <= set(names):
        return {}
    offsets = sample_offsets(plan)
    t, (y, yd, u) = M.pair_samples(
        np.atleast_1d(data["time"]), [np.atleast_1d(data[c]) for c in (ms.y, ms.y_d, ms.u)],
        [offsets.get(c, 0) for c in (ms.y, ms.y_d, ms.u)])
    return M.tracking_metrics(t, y - yd, u, sorted({ev.t_applied for ev in plan_events}),
                              threshold=ms.threshold, t_from=sc.metrics_from,
                              t_end=sc.stop_time)


def _read(run_dir: Path):
    """result.csv of a run (no warning for a run that failed before its first row)."""
    import warnings

    from .engine.recorder import read_result

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return read_result(run_dir / "result.csv")


def _failure_message(outcome, summary: dict) -> str | None:
    """The run's failure, with the first error the failed FMU logged (pythonfmu's own fatal message
    after it says only 'PyObject_CallMethod unknown error')."""
    if outcome.status == "ok":
        return None
    logged = next((m["text"] for m in summary.get("fmu_messages", [])
                   if m.get("instance") == outcome.failed_instance and m.get("status") == "error"),
                  None)
    if logged and logged not in (outcome.message or ""):
        return f"{outcome.message} (logged: {' '.join(logged.split())})"
    return outcome.message


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}g}"


def compare(sc: Scenario, names: list[str], out: Path, *, root: Path = PROJECT_ROOT,
            fmu_paths: dict[str, Path] | None = None, engine: str = "fmpy",
            log: Callable[[str], None] | None = None, figures: bool = True) -> dict[str, Any]:
    """Run ``sc`` once per controller in ``names``; write the run directories and the comparison.

    fmu_paths : optional ``{controller: FMU path}`` replacing :data:`CONTROLLERS`' default paths.

    Returns ``{"scenario", "rows": [...], "notes": {controller: [...]}, "files": [...]}``; each
    row holds the controller, its run status and message, and the metrics.
    """
    from .engine.run import run

    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown:
        raise ScenarioError(f"unknown controller '{unknown[0]}' (known: "
                            f"{', '.join(CONTROLLERS)})")
    if len(set(names)) != len(names):
        raise ScenarioError(f"--controllers lists a controller twice: {','.join(names)}")
    fmu_paths = fmu_paths or {}
    out = Path(out)
    plans = {}
    notes: dict[str, list[str]] = {}
    for name in names:  # bind all first: broken input is reported before anything runs
        variant, notes[name] = for_controller(sc, CONTROLLERS[name], root, fmu_paths.get(name))
        plans[name] = bind(variant)
    rows = []
    for name in names:
        plan = plans[name]
        outcome, summary = run(plan, out / name, engine=engine)
        met = _metrics(out / name, plan)
        rows.append({"controller": name, "status": outcome.status,
                     "message": _failure_message(outcome, summary),
                     "fmu": str(plan.models[INSTANCE].path), "wall_time_s": summary["wall_time_s"],
                     **{k: met.get(k) for k in ("rms_e", "max_abs_e", "rms_e_last_20s",
                                                "max_abs_e_last_20s", "max_abs_u",
                                                "chatter_rms_du")},
                     "recovery": met.get("recovery", [])})
        if log is not None:
            r = rows[-1]
            log(f"{name}: {r['status']}, RMS e {_fmt(r['rms_e'])} rad, max |e| "
                f"{_fmt(r['max_abs_e'])} rad, max |u| {_fmt(r['max_abs_u'])}, "
                f"wall {r['wall_time_s']:.1f} s")
    result = {"scenario": sc.name, "description": sc.description, "stop_time": sc.stop_time,
              "metrics_from": sc.metrics_from, "threshold": sc.metrics.threshold,
              "rows": rows, "notes": notes}
    files = _write_tables(out, result)
    if figures:
        files += _overlay(out, sc, names)
    result["files"] = [str(f) for f in files]
    with open(out / "comparison.json", "w", encoding="utf-8") as f:
        json.dump(result, f, indent=1, default=str)
    return result


def _write_tables(out: Path, result: dict[str, Any]) -> list[Path]:
    rows = result["rows"]
    event_times = sorted({r["event_time"] for row in rows for r in row["recovery"]})
    header = ["controller", "status", "rms_e", "max_abs_e", "rms_e_last_20s", "max_abs_u",
              "chatter_rms_du"] + [f"recovery_{t:g}s" for t in event_times] + ["wall_time_s"]
    path_csv = out / "comparison.csv"
    with open(path_csv, "w", encoding="utf-8", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            rec = {r["event_time"]: r["recovery_s"] for r in row["recovery"]}
            w.writerow([row["controller"], row["status"]]
                       + ["" if row[k] is None else repr(row[k]) for k in header[2:7]]
                       + ["" if rec.get(t) is None else repr(rec[t]) for t in event_times]
                       + [repr(row["wall_time_s"])])
    t_from = result["metrics_from"]
    lines = [
        f"# Comparison: scenario {result['scenario']}",
        "",
        f"{result['description']}",
        "",
        f"Metrics over t >= {t_from:g} s (tracking), e = y - y_d; recovery: time after an event "
        f"until |e| < {result['threshold']:g} rad for good (n/a: not settled before the next "
        "event or the end).",
        "",
        "| controller | status | RMS e [rad] | max abs e [rad] | RMS e, last 20 s [rad] | "
        "max abs u | chatter (RMS du) | "
        + "".join(f"recovery after {t:g} s [s] | " for t in event_times) + "wall [s] |",
        "|---" * (8 + len(event_times)) + "|",
    ]
    for row in rows:
        rec = {r["event_time"]: r["recovery_s"] for r in row["recovery"]}
        lines.append(
            f"| {row['controller']} | {row['status']} | {_fmt(row['rms_e'])} | "
            f"{_fmt(row['max_abs_e'])} | {_fmt(row['rms_e_last_20s'])} | "
            f"{_fmt(row['max_abs_u'])} | {_fmt(row['chatter_rms_du'])} | "
            + "".join(f"{_fmt(rec.get(t), 3)} | " for t in event_times)
            + f"{row['wall_time_s']:.1f} |")
    lines += ["", "Controllers:", ""]
    for row in rows:
        c = CONTROLLERS[row["controller"]]
        lines.append(f"- **{c.name}**: {c.label}; FMU `{Path(row['fmu']).name}`"
                     + (f"; run {row['status']}: {row['message']}" if row["status"] != "ok"
                        else ""))
    if any(result["notes"].values()):
        lines += ["", "How the scenario was adapted to each controller:", ""]
        for name, items in result["notes"].items():
            for item in items:
                lines.append(f"- {name}: {item}")
    path_md = out / "comparison.md"
    path_md.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return [path_csv, path_md]


def _overlay(out: Path, sc: Scenario, names: list[str]) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ms = sc.metrics
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True,
                             gridspec_kw={"height_ratios": [2, 1.5, 1.5]})
    ref_drawn = False
    for i, name in enumerate(names):
        d = _read(out / name)
        if d.size == 0 or not {ms.y, ms.y_d, ms.u} <= set(d.dtype.names or ()):
            continue
        t = np.atleast_1d(d["time"])
        tr = t >= sc.metrics_from - 1e-9
        if not ref_drawn:
            axes[0].plot(t, d[ms.y_d], "k--", lw=1.0, label="$y_d$")
            ref_drawn = True
        axes[0].plot(t, d[ms.y], f"C{i}", lw=0.9, label=f"{name}")
        axes[1].plot(t[tr], (d[ms.y] - d[ms.y_d])[tr], f"C{i}", lw=0.8, label=name)
        axes[2].plot(t, d[ms.u], f"C{i}", lw=0.7, label=name)
    axes[0].set_ylabel("y [rad]")
    axes[1].set_yscale("symlog", linthresh=0.01)     # the controllers' errors differ by decades
    axes[1].set_ylabel("$y - y_d$ [rad] (linear within 0.01)")
    axes[2].set_ylabel("u")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
        if sc.start_time < 0:
            ax.axvspan(sc.start_time, 0.0, color="0.92", zorder=0, lw=0)
        for ev in sorted({e.time for e in sc.events}):
            ax.axvline(ev, color="0.6", lw=0.6, ls=":")
    axes[0].set_title(f"Scenario {sc.name}: {', '.join(names)} (shaded: before tracking)")
    path = out / "comparison.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return [path]
