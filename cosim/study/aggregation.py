"""A study's results from its run records: each run's status, the aggregate of study.json.

Run status (one per run, in ``runs.csv``):

``ok``
    completed within the bounds;
``diverged``
    ``|y|`` or ``|y - y_d|`` beyond the ``[divergence]`` bounds, or ``y`` not finite (whether or not
    an FMU failed afterwards; the FMU's message is kept);
``error``
    an FMU failed (fmi2Discard/Error/Fatal) or the run could not be set up;
``timeout``
    not finished within ``timeout`` (stopped between two steps; a run stuck inside one FMU call
    is cancelled by the client and its worker restarted);
``crashed``
    the worker process died during the run (the scheduler gave up on the task).
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .expansion import RunSpec
from .records import finite
from .schema import Divergence, Study

__all__ = ["STATUSES", "SUMMARISED", "PERCENTILES", "classify", "flatten_metrics", "aggregate"]

STATUSES = ("ok", "diverged", "error", "timeout", "crashed")
SUMMARISED = ("rms_e", "max_abs_e", "max_abs_u", "chatter_rms_du", "max_abs_y")
PERCENTILES = (5, 25, 50, 75, 95)


def classify(master_status: str, master_message: str | None, timed_out: bool,
             metrics: Mapping[str, Any], y_stats: Mapping[str, Any] | None,
             bounds: Divergence) -> tuple[str, str | None]:
    """The run's status and message from what the master reported and the trajectory.

    ``y_stats``: ``{"max_abs_y": float | None, "finite": bool}`` over the whole run (None when
    ``y`` was not recorded). Divergence takes precedence: an FMU that fails because its inputs
    blew up reports the consequence, not the cause.
    """
    reasons = []
    if y_stats is not None:
        if not y_stats.get("finite", True):
            reasons.append("y is not finite")
        m = y_stats.get("max_abs_y")
        if m is not None and math.isfinite(m) and m > bounds.max_abs_y:
            reasons.append(f"max |y| = {m:.4g} rad > {bounds.max_abs_y:.4g}")
    me = metrics.get("max_abs_e")
    if isinstance(me, float) and math.isfinite(me) and me > bounds.max_abs_e:
        reasons.append(f"max |y - y_d| = {me:.4g} rad > {bounds.max_abs_e:.4g}")
    if reasons:
        tail = f"; then {master_message}" if master_status != "ok" and master_message else ""
        return "diverged", "; ".join(reasons) + tail
    if timed_out:
        return "timeout", master_message
    if master_status == "ok":
        return "ok", None
    return "error", master_message


def flatten_metrics(m: Mapping[str, Any]) -> dict[str, Any]:
    """Summary metrics as flat columns: ``recovery`` becomes ``recovery_<t_event>s``."""
    out = {}
    for k, v in m.items():
        if k == "recovery":
            for r in v or ():
                out[f"recovery_{r['event_time']:g}s"] = r["recovery_s"]
        elif isinstance(v, (dict, list)):
            continue
        else:
            out[k] = v
    return out


def _stats(xs: Sequence[float]) -> dict[str, Any]:
    a = np.asarray([x for x in xs if finite(x)], dtype=float)
    if a.size == 0:
        return {"n": 0}
    out: dict[str, Any] = {"n": int(a.size), "mean": float(a.mean()), "min": float(a.min())}
    for p in PERCENTILES:
        out[f"p{p}"] = float(np.percentile(a, p))
    out["max"] = float(a.max())
    return out


def _recovery_names(recs: Iterable[Mapping]) -> list[str]:
    names = {k for rec in recs for k in rec.get("metrics", {}) if k.startswith("recovery_")}
    return sorted(names, key=lambda k: float(k[len("recovery_"):-1]))


def _counted(done: Sequence[Mapping]) -> dict[str, Any]:
    """Status counts, success rate and percentiles of the metrics over ``done`` (ok runs); a
    recovery that never settled counts as unsettled (and is left out of its percentiles)."""
    counts = {s: 0 for s in STATUSES}
    for rec in done:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    ok = [rec for rec in done if rec["status"] == "ok"]
    names = list(SUMMARISED) + _recovery_names(done)
    out = {"finished": len(done), "status_counts": counts,
           "success_rate": (len(ok) / len(done)) if done else None,
           "metrics": {m: _stats([rec["metrics"].get(m) for rec in ok]) for m in names}}
    for m in _recovery_names(done):
        out["metrics"][m]["unsettled"] = sum(1 for rec in ok if rec["metrics"].get(m) is None)
    return out


def aggregate(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping]) -> dict:
    """The content of ``study.json`` (pure): counts, success rate, percentiles, worst case; with an
    anchor, the anchor's figures (same samples) and the ratios of the percentiles to them."""
    anchor_runs = [r for r in runs if r.controller != "nfbc"]
    runs = [r for r in runs if r.controller == "nfbc"]
    done = [records[r.run_id] for r in runs if r.run_id in records]
    counts = {s: 0 for s in STATUSES}
    for rec in done:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    ok = [rec for rec in done if rec["status"] == "ok"]
    metric = study.metric
    worst = None
    cands = [rec for rec in ok if finite(rec["metrics"].get(metric))]
    if cands:
        w = max(cands, key=lambda rec: rec["metrics"][metric])
        worst = {"run_id": w["run_id"], "index": w["index"], "values": w["values"],
                 metric: w["metrics"][metric],
                 **{k: w["metrics"].get(k) for k in SUMMARISED if k != metric}}
    names = [metric] + [m for m in SUMMARISED if m != metric] + _recovery_names(done)
    out = {
        "study": study.name,
        "description": study.description,
        "study_file": str(study.source) if study.source else None,
        "scenario": str(study.scenario),
        "stop_time": study.stop_time,
        "step": study.step,
        "engine": study.engine,
        "varied": [{"name": a.name, "kind": "grid", "relative": a.relative,
                    "values": list(a.values)} for a in study.grid]
                  + [{"name": d.name, "kind": d.kind, "relative": d.relative,
                      "params": list(d.params)} for d in study.draws],
        "samples": study.samples,
        "seed": study.seed,
        "runs": len(runs),
        "finished": len(done),
        "complete": len(done) == len(runs) and all(r.run_id in records for r in anchor_runs),
        "status_counts": counts,
        "success_rate": (len(ok) / len(done)) if done else None,
        "metric": metric,
        "percentiles_over": "runs with status ok",
        "metrics": {m: _stats([rec["metrics"].get(m) for rec in ok]) for m in names},
        "worst_case": worst,
        "anchor": None,
        "failures": [{"run_id": rec["run_id"], "index": rec["index"], "values": rec["values"],
                      "status": rec["status"], "message": rec["message"]}
                     for rec in sorted(done, key=lambda r: r["index"])
                     if rec["status"] != "ok"][:200],
    }
    for m in _recovery_names(done):
        out["metrics"][m]["unsettled"] = sum(1 for rec in ok if rec["metrics"].get(m) is None)
    if study.anchor:
        adone = [records[r.run_id] for r in anchor_runs if r.run_id in records]
        anc = {"controller": study.anchor, "runs": len(anchor_runs), **_counted(adone)}
        ratios = {}
        for m, st in out["metrics"].items():
            a_st = anc["metrics"].get(m, {})
            ratios[m] = {p: (st[p] / a_st[p] if finite(st.get(p)) and finite(a_st.get(p))
                             and a_st[p] > 0 else None) for p in ("p50", "p95")}
        anc["ratio"] = ratios   # this controller's percentile over the anchor's
        out["anchor"] = anc
    return out
