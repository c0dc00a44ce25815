"""``runs.csv``: one row per finished run, varied values, status and metrics."""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from .expansion import RunSpec
from .schema import Study

__all__ = ["table", "write_table"]

_FIXED_COLS = ("run_id", "index", "sample")
_STATUS_COLS = ("status", "message", "failed_instance", "steps_completed", "steps",
                "wall_time_s", "cpu_time_s", "worker")


def table(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping],
          nominal: Mapping[str, float]) -> tuple[list[str], list[list[Any]]]:
    """``runs.csv`` as a header and rows, finished runs only, in study order (pure)."""
    rel = set(study.relative)
    cols = list(_FIXED_COLS) + (["controller"] if study.anchor else []) + [c for n in study.varied
                                for c in ((n, f"{n}/nominal") if n in rel else (n,))]
    cols += list(_STATUS_COLS)
    mcols: list[str] = []
    for r in runs:
        rec = records.get(r.run_id)
        if rec is not None:
            mcols += [k for k in rec["metrics"] if k not in mcols]
    rows = []
    for r in runs:
        rec = records.get(r.run_id)
        if rec is None:
            continue
        vals = r.value_map
        row: list[Any] = [r.run_id, r.index, r.sample] + ([r.controller] if study.anchor else [])
        for n in study.varied:
            row.append(vals[n])
            if n in rel:
                row.append(vals[n] / nominal[n] if nominal.get(n) else None)
        row += [rec.get(c) for c in _STATUS_COLS]
        row += [rec["metrics"].get(c) for c in mcols]
        rows.append(row)
    return cols + mcols, rows


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return " ".join(str(v).split())


def write_table(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """Write a CSV atomically (``None`` and non-finite floats as empty cells)."""
    path = Path(path)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_cell(v) for v in row])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    tmp.replace(path)
    return path
