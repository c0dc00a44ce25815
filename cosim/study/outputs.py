"""The output directory of a study: journal, per-run summaries, table, aggregate, figures::

    DIR/manifest.json        what the study is (its fingerprint guards --resume)
    DIR/runs.jsonl           one JSON record per finished run, appended as runs finish (journal)
    DIR/runs.csv             one row per run: varied values, status, message, every metric
    DIR/study.json           the aggregate: success rate, percentiles, worst case, failures
    DIR/runs/<run_id>/summary.json   each run's full summary (as ``nfbc run`` writes it)
    DIR/heatmap_<metric>.png (2-D grid) | DIR/line_<metric>.png (1-D grid)
    DIR/distribution_<metric>.png (Monte Carlo: histogram and empirical CDF)
"""
from __future__ import annotations

import json
import os
import time as _time
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Mapping

from ..scenarios.schema import FmuSpec, Scenario
from .aggregation import aggregate
from .figures import make_figures
from .prepare import Prepared
from .records import one_line, plain, sha256_bytes
from .schema import StudyError
from .tables import table, write_table

__all__ = ["read_journal", "Outputs", "check_out_dir", "snapshot_fmus"]


def read_journal(path: Path) -> list[dict]:
    """The records of ``runs.jsonl``; a torn last line (the process was killed) is dropped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # the write the kill interrupted
            raise StudyError(f"{path}: line {i + 1} is not valid JSON") from None
        if not line.endswith("\n"):
            break
        out.append(rec)
    return out


class Outputs:
    """The output directory: journal, per-run summaries, table, aggregate, figures."""

    def __init__(self, prep: Prepared, out_dir: Path, resume: bool):
        from ..engine.recorder import write_summary

        self._write_summary = write_summary
        self.prep = prep
        self.dir = Path(out_dir)
        if self.dir.exists() and not self.dir.is_dir():
            raise StudyError(f"--out {self.dir} exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.journal = self.dir / "runs.jsonl"
        manifest = self.dir / "manifest.json"
        old = read_journal(self.journal)
        check_out_dir(self.dir, resume)
        if resume and manifest.exists():
            try:
                was = json.loads(manifest.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                was = {}
            if was.get("fingerprint") != prep.fingerprint:
                a, b = was.get("identity", {}), prep.manifest["identity"]
                diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)] or ["?"]
                raise StudyError(f"--resume: {self.dir} holds a study with another "
                                 f"{', '.join(diff)} (base scenario, stop time, engine, [set], "
                                 "[[faults]], [divergence] and FMUs must be the same); use "
                                 "another --out")
        # drop a torn last line, keep the valid records
        body = "".join(json.dumps(r, allow_nan=False) + "\n" for r in old)
        if self.journal.exists() and self.journal.read_text(encoding="utf-8") != body:
            tmp = self.journal.with_name("runs.jsonl.tmp")
            tmp.write_text(body, encoding="utf-8")
            tmp.replace(self.journal)
        ids = {r.run_id for r in prep.runs}
        self.records: dict[str, dict] = {r["run_id"]: r for r in old if r.get("run_id") in ids}
        body = dict(prep.manifest)
        body["fmu_files"] = {inst: os.path.relpath(p, self.dir)
                             for inst, p in body["fmu_files"].items()}
        tmp = manifest.with_name("manifest.json.tmp")
        tmp.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
        tmp.replace(manifest)
        self._fh = open(self.journal, "a", encoding="utf-8")
        self._last_table = 0.0

    def record(self, rec: dict) -> None:
        """Persist one finished run (journal first: it is what --resume trusts)."""
        summary = rec.pop("summary", None)
        rec = plain(rec)
        self._fh.write(json.dumps(rec, allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.records[rec["run_id"]] = rec
        if summary is not None:
            run_dir = self.dir / "runs" / rec["run_id"]
            run_dir.mkdir(parents=True, exist_ok=True)
            self._write_summary(run_dir, summary)
        if _time.monotonic() - self._last_table > 2.0:
            self.write_table()

    def write_table(self) -> Path:
        self._last_table = _time.monotonic()
        header, rows = table(self.prep.study, self.prep.runs, self.records, self.prep.nominal)
        return write_table(self.dir / "runs.csv", header, rows)

    def finish(self, figures: bool, extra: Mapping[str, Any]) -> dict:
        self._fh.close()
        self.write_table()
        agg = aggregate(self.prep.study, self.prep.runs, self.records)
        agg.update(extra)
        agg["figures"] = []
        if figures and self.records:
            try:
                agg["figures"] = [p.name for p in make_figures(
                    self.prep.study, self.prep.runs, self.records, self.dir)]
            except Exception as exc:  # a figure is not worth losing the aggregate
                agg["figures_error"] = one_line(exc)
        path = self.dir / "study.json"
        tmp = path.with_name("study.json.tmp")
        tmp.write_text(json.dumps(plain(agg), indent=2, allow_nan=False) + "\n",
                       encoding="utf-8")
        tmp.replace(path)
        return agg


def check_out_dir(out_dir: Path, resume: bool) -> None:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise StudyError(f"--out {out_dir} exists and is not a directory")
    n = len(read_journal(out_dir / "runs.jsonl"))
    if n and not resume:
        raise StudyError(f"{out_dir} holds {n} finished runs of a study: add --resume to "
                         "continue it, or choose another --out")


def snapshot_fmus(out_dir: Path, base: Scenario, resume: bool,
                   say: Callable[[str], None]) -> Scenario:
    """``base`` running on the study's own copies of its FMUs, ``DIR/fmus/<sha256>/<file>``.

    A new study copies the scenario's FMU files (read once: a rebuild of ``dist/`` during the
    study changes nothing); ``--resume`` runs on the copies the study started with, so the
    remaining runs use the same FMUs as the finished ones.
    """
    out_dir = Path(out_dir)
    check_out_dir(out_dir, resume)
    manifest = out_dir / "manifest.json"
    if resume and manifest.exists():
        try:
            files = json.loads(manifest.read_text(encoding="utf-8")).get("fmu_files", {})
        except (OSError, json.JSONDecodeError):
            files = {}
        paths = {inst: out_dir / rel for inst, rel in files.items()}
        if {f.name for f in base.fmus} == set(paths) and all(p.is_file() for p in paths.values()):
            changed = [f.name for f in base.fmus
                       if sha256_bytes(Path(f.path).read_bytes())
                       != sha256_bytes(paths[f.name].read_bytes())]
            if changed:
                say(f"resuming on the study's copies of the FMUs ({out_dir / 'fmus'}); the "
                    f"scenario's files of {', '.join(changed)} have changed since")
            return replace(base, fmus=tuple(FmuSpec(f.name, paths[f.name]) for f in base.fmus))
    fmus = []
    for f in base.fmus:
        data = Path(f.path).read_bytes()
        dest = out_dir / "fmus" / sha256_bytes(data)[:16] / Path(f.path).name
        if not dest.is_file():
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".tmp")
            tmp.write_bytes(data)
            tmp.replace(dest)
        fmus.append(FmuSpec(f.name, dest))
    return replace(base, fmus=tuple(fmus))
