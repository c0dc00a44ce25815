"""The adaptive design's figures against its targets, from the family studies and the scenarios.

Reads the study directories that ``make envelope`` writes (benchmarks/envelope, envelope-payload,
payload-stiffness, monte-carlo-plant: study.json and runs.csv), runs the paper scenarios and the
fault scenarios through the FMPy master from dist/ (nfbc run's figures), and writes one table:
figure, measured, target, met.

    .venv/bin/python benchmarks/envelope_report.py --out benchmarks/envelope.md
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _study(name: str) -> tuple[dict | None, list[dict]]:
    d = ROOT / "benchmarks" / name
    if not (d / "study.json").is_file():
        return None, []
    agg = json.loads((d / "study.json").read_text())
    with open(d / "runs.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return agg, rows


def _f(x, digits=3):
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{digits}g}"


def _scenario(name: str, window: tuple[float, float]) -> dict:
    from cosim.engine.run import run
    from cosim.engine.recorder import read_result
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario

    with tempfile.TemporaryDirectory() as tmp:
        outcome, _ = run(bind(load_scenario(name, root=ROOT)), Path(tmp))
        r = read_result(Path(tmp))
    t = r["time"]
    w = (t >= window[0] - 1e-9) & (t <= window[1] + 1e-9)
    e, u = (r["y"] - r["y_d"])[w], r["u"][t >= -1e-9]
    return {"status": outcome.status, "rms_e": float(np.sqrt(np.mean(e ** 2))),
            "rms_du": float(np.sqrt(np.mean(np.diff(u) ** 2))),
            "max_abs_u": float(np.max(np.abs(u)))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-scenarios", action="store_true", help="studies only")
    args = ap.parse_args(argv)
    rows = []

    def add(figure, measured, target, met):
        rows.append((figure, measured, target, "yes" if met else "**no**"))

    env, env_rows = _study("envelope")
    if env:
        m, a = env["metrics"], env["anchor"]
        add("envelope: runs ok", f"{env['status_counts']['ok']}/{env['finished']} "
            f"({100 * env['success_rate']:.1f} %); anchor {a['status_counts']['ok']}/"
            f"{a['finished']}", ">= 99 %", env["success_rate"] >= 0.99)
        add("envelope: RMS e p95 / max (ok runs)",
            f"{_f(m['rms_e']['p95'])} / {_f(m['rms_e']['max'])} rad", "<= 0.005 / <= 0.01",
            m["rms_e"]["p95"] <= 0.005 and m["rms_e"]["max"] <= 0.01)
        add("envelope: RMS du p95, max abs u (ok runs)",
            f"{_f(m['chatter_rms_du']['p95'])} N.m, {_f(m['max_abs_u']['max'])} N.m",
            "<= 1, <= 15", m["chatter_rms_du"]["p95"] <= 1 and m["max_abs_u"]["max"] <= 15)
        r = a["ratio"]["rms_e"]["p95"]
        add("envelope: p95 RMS e / anchor's p95",
            f"{_f(r)} ({_f(m['rms_e']['p95'])} / {_f(a['metrics']['rms_e']['p95'])})", "<= 2",
            r is not None and r <= 2)
        stopped = [f for f in env["failures"] if "left the bound y_max" in (f["message"] or "")]
        over = [f for f in env["failures"] if "at t = -" in (f["message"] or "")
                and f["status"] == "diverged"]
        add("envelope: commissioning within y_max = 1.6 rad, never over the top",
            f"{len(over)} over the top while commissioning; {len(stopped)} stopped by the bound "
            f"(error saying so); max abs y of ok runs {_f(m['max_abs_y']['max'])} rad (tracking "
            "included)", "no run over the top; a clear error otherwise", not over)
    envp, envp_rows = _study("envelope-payload")
    if envp:
        rec = []
        for row in envp_rows:
            if row.get("controller", "nfbc") == "nfbc" and row["status"] == "ok":
                for key in ("recovery_15s", "recovery_25s"):
                    rec.append(float(row[key]) if row.get(key) else math.inf)
        p95 = float(np.percentile(rec, 95)) if rec else math.nan
        add("envelope-payload: runs ok; recovery to 0.05 rad after each change, p95",
            f"{envp['status_counts']['ok']}/{envp['finished']} "
            f"({100 * envp['success_rate']:.1f} %); {_f(p95)} s", ">= 97 %; <= 1 s",
            envp["success_rate"] >= 0.97 and p95 <= 1.0)
    grid, _ = _study("payload-stiffness")
    if grid:
        add("payload-stiffness grid: ok, worst RMS e",
            f"{grid['status_counts']['ok']}/{grid['finished']}, "
            f"{_f(grid['metrics']['rms_e']['max'])}", "30/30, <= 0.01",
            grid["status_counts"]["ok"] == 30 and grid["metrics"]["rms_e"]["max"] <= 0.01)
    mc, _ = _study("monte-carlo-plant")
    if mc:
        add("monte-carlo-plant: ok", f"{mc['status_counts']['ok']}/{mc['finished']}", "64/64",
            mc["status_counts"]["ok"] == 64)
    if not args.no_scenarios:
        s = _scenario("faults/noise-1e-3", (0.0, 40.0))
        add("faults/noise-1e-3: RMS e, RMS du", f"{_f(s['rms_e'])}, {_f(s['rms_du'])} N.m",
            "<= 0.01, <= 2", s["rms_e"] <= 0.01 and s["rms_du"] <= 2)
        s = _scenario("faults/noise-1e-4", (0.0, 40.0))
        add("faults/noise-1e-4: RMS du", f"{_f(s['rms_du'])} N.m (RMS e {_f(s['rms_e'])})",
            "<= 0.5", s["rms_du"] <= 0.5)
        s = _scenario("faults/stuck-sensor", (0.0, 40.0))
        add("faults/stuck-sensor: max abs u", f"{_f(s['max_abs_u'])} N.m", "<= 20",
            s["max_abs_u"] <= 20)
        a = _scenario("paper-payload", (0.0, 40.0))
        b = _scenario("paper-100s", (50.0, 100.0))
        add("paper scenarios a / b (noise-free)", f"{_f(a['rms_e'])} / {_f(b['rms_e'])}",
            "<= 0.0050 / <= 0.0011", a["rms_e"] <= 0.005 and b["rms_e"] <= 0.0011)
        dc = _scenario("dc-motor-arm", (0.0, 40.0))
        add("dc-motor-arm", _f(dc["rms_e"]), "<= 0.0025", dc["rms_e"] <= 0.0025)
    head = (f"Measured {time.strftime('%Y-%m-%d')} on {platform.node()} "
            f"({platform.processor() or platform.machine()}, {platform.python_version()}); "
            "figures in rad, N.m.\n\n| figure | measured | target | met |\n|---|---|---|---|\n")
    text = head + "".join(f"| {a} | {b} | {c} | {d} |\n" for a, b, c, d in rows)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
