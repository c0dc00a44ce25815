"""One hour of simulated tracking through the FMPy master: drift, covariance, memory.

Builds the plant and controller FMUs from the working tree into a temporary directory, runs a
scenario (default ``long-1h``: 3600 s of tracking after the 10-s commissioning, 361,000 steps, a
2-min 4-kg payload in every 10-min window) with :func:`cosim.engine.run.run`, and every ``--every``
steps samples, from a progress hook:

* the process's resident set size (``psutil`` if installed, else ``/proc/self/statm``) and its peak
  (``resource.getrusage``);
* the controller's FMU state (``fmi2GetFMUstate`` + ``fmi2SerializeFMUstate``, decoded with the
  project's state format): the RLS covariances P (largest and smallest eigenvalue, trace), the
  norm of the consequents Theta, the observer state.

After the run it streams ``result.csv`` (never loaded whole) and prints per 10-min window: RMS and
max of e = y - y_d, max |u|, RMS of the observer errors x_hat_1 - x_1 and x_hat_2 - x_2, the mean
identified f_4 and g_4, sigma_hat and K_hat; then the RSS and P samples and the run's status.
Figures go to ``benchmarks/long_run.json`` (or ``--json``). Not a test: it takes minutes
(~0.5 ms of CPU per step on the development machine; wall time depends on the load).

    .venv/bin/python benchmarks/long_run.py                       # long-1h, 3600 s
    .venv/bin/python benchmarks/long_run.py --scenario paper-100s --stop-time 3600
    .venv/bin/python benchmarks/long_run.py --stop-time 600 --every 3000   # a quick look
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))


def rss_mb() -> float:
    """Current resident set size of this process [MB]."""
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except ImportError:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


class InstanceRegistry:
    """Remembers the master's :class:`cosim.engine.instance.FmuInstance` objects (to sample FMU states)."""

    def __init__(self):
        from cosim.engine import instance as master

        self.instances: dict[str, object] = {}
        self._cls = master.FmuInstance
        self._init = original = master.FmuInstance.__init__
        registry = self

        def init(inst, name, model, router):
            original(inst, name, model, router)
            registry.instances[name] = inst

        master.FmuInstance.__init__ = init

    def close(self):
        self._cls.__init__ = self._init


def controller_state(inst) -> dict:
    """P, Theta and the observer state of the controller FMU, read through its serialised state."""
    from fmu_src.core.state import ControllerState
    from fmu_src.fmi.state_codec import decode_state

    slave = inst.slave
    handle = slave.getFMUstate()
    try:
        blob = bytes(slave.serializeFMUstate(handle))
    finally:
        slave.freeFMUstate(handle)
    state = ControllerState.from_bytes(decode_state(blob)["state"]["controller"])
    eig = [np.linalg.eigvalsh(0.5 * (P + P.T)) for P in state.P]
    return {
        "P_max_eig": float(max(e.max() for e in eig)),
        "P_min_eig": float(min(e.min() for e in eig)),
        "P_trace": float(sum(np.trace(P) for P in state.P)),
        "P_finite": bool(all(np.all(np.isfinite(P)) for P in state.P)),
        "theta_norm": float(math.sqrt(sum(float(th @ th) for th in state.theta))),
        "xe_finite": bool(np.all(np.isfinite(state.xe))),
        "state_bytes": len(blob),
    }


def window_figures(csv_path: Path, window: float, t_from: float = 0.0) -> list[dict]:
    """Per-window statistics of result.csv, streamed row by row."""
    with open(csv_path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader)
        col = {name: j for j, name in enumerate(header)}

        def get(row, name):
            j = col.get(name)
            return float(row[j]) if j is not None else math.nan

        out: list[dict] = []
        acc = None
        for row in reader:
            t = float(row[0])
            if t < t_from - 1e-9:
                continue
            w = int((t - t_from + 1e-9) // window)
            if acc is None or acc["w"] != w:
                if acc is not None:
                    out.append(_finish(acc, window, t_from))
                acc = {"w": w, "n": 0, "se": 0.0, "emax": 0.0, "umax": 0.0, "s1": 0.0, "s2": 0.0,
                       "f4": 0.0, "g4": 0.0, "sig": 0.0, "K": math.nan, "nonfinite": 0}
            y, yd, u = get(row, "y"), get(row, "y_d"), get(row, "u")
            e = y - yd
            vals = (e, u)
            if not all(math.isfinite(v) for v in vals):
                acc["nonfinite"] += 1
                continue
            acc["n"] += 1
            acc["se"] += e * e
            acc["emax"] = max(acc["emax"], abs(e))
            acc["umax"] = max(acc["umax"], abs(u))
            acc["s1"] += (get(row, "x_hat[1]") - get(row, "x[1]")) ** 2
            acc["s2"] += (get(row, "x_hat[2]") - get(row, "x[2]")) ** 2
            acc["f4"] += get(row, "f_hat[4]")
            acc["g4"] += get(row, "g_hat[4]")
            acc["sig"] += get(row, "sigma_hat")
            acc["K"] = get(row, "K_hat")
        if acc is not None:
            out.append(_finish(acc, window, t_from))
    return out


def _finish(acc: dict, window: float, t_from: float) -> dict:
    n = max(acc["n"], 1)
    return {
        "from_s": t_from + acc["w"] * window, "to_s": t_from + (acc["w"] + 1) * window,
        "samples": acc["n"], "non_finite": acc["nonfinite"],
        "rms_e": math.sqrt(acc["se"] / n), "max_abs_e": acc["emax"], "max_abs_u": acc["umax"],
        "rms_xhat1_err": math.sqrt(acc["s1"] / n), "rms_xhat2_err": math.sqrt(acc["s2"] / n),
        "mean_f4": acc["f4"] / n, "mean_g4": acc["g4"] / n, "mean_sigma_hat": acc["sig"] / n,
        "K_hat_end": acc["K"],
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="long-1h")
    ap.add_argument("--stop-time", type=float, default=None,
                    help="override the scenario's stop time (long-1h: 3600 s)")
    ap.add_argument("--every", type=int, default=6000, help="steps between samples (6000: 60 s)")
    ap.add_argument("--window", type=float, default=600.0, help="[s] statistics window")
    ap.add_argument("--out", default=None, help="run directory (default: a temporary one, removed)")
    ap.add_argument("--json", default=str(HERE / "long_run.json"))
    args = ap.parse_args(argv)

    from cosim.build import build_fmus
    from cosim.engine.run import run
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario, with_overrides

    work = Path(tempfile.mkdtemp(prefix="nfbc-long-run-"))
    build_fmus(work / "dist", ("plant", "controller"))
    sc = load_scenario(args.scenario, root=work)
    if args.stop_time is not None:
        sc = with_overrides(sc, stop_time=args.stop_time)
    plan = bind(sc)
    out = Path(args.out) if args.out else work / "run"
    n = sc.n_steps
    print(f"{sc.name}: {sc.start_time:g} .. {sc.stop_time:g} s, {n} steps of {sc.step:g} s; "
          f"sampling every {args.every} steps; results in {out}", flush=True)

    registry = InstanceRegistry()
    samples: list[dict] = []
    t_wall0 = time.perf_counter()
    cpu0 = time.process_time()

    def sample(k: int) -> None:
        entry = {"step": k, "t": sc.time_at(k), "wall_s": time.perf_counter() - t_wall0,
                 "cpu_s": time.process_time() - cpu0, "rss_mb": rss_mb(),
                 "peak_rss_mb": peak_rss_mb()}
        ctrl = registry.instances.get("controller")
        if ctrl is not None:
            try:
                entry.update(controller_state(ctrl))
            except Exception as exc:  # the benchmark reports, it does not stop the run
                entry["state_error"] = " ".join(str(exc).split())
        samples.append(entry)
        print(f"  step {k:>7} t = {entry['t']:>8.1f} s  wall {entry['wall_s']:7.1f} s  "
              f"RSS {entry['rss_mb']:6.1f} MB  P eig [{entry.get('P_min_eig', math.nan):.3g}, "
              f"{entry.get('P_max_eig', math.nan):.3g}]  |Theta| "
              f"{entry.get('theta_norm', math.nan):.4g}", flush=True)

    def progress(k: int, total: int) -> None:
        if k == 1 or k % args.every == 0 or k == total:
            sample(k)

    try:
        outcome, summary = run(plan, out, progress=progress)
    finally:
        registry.close()
    wall = time.perf_counter() - t_wall0
    cpu = time.process_time() - cpu0
    windows = window_figures(out / "result.csv", args.window)

    print(f"\nstatus {outcome.status}" + (f": {outcome.message}" if outcome.message else ""))
    print(f"{summary['steps_completed']} steps, wall {wall:.0f} s, CPU {cpu:.0f} s "
          f"({1e3 * cpu / max(1, summary['steps_completed']):.3f} ms CPU per step), "
          f"result.csv {(out / 'result.csv').stat().st_size / 2**20:.0f} MB")
    hdr = ("window [s]", "RMS e", "max|e|", "max|u|", "RMS xh1-x1", "RMS xh2-x2", "mean f4",
           "mean g4", "sigma_hat", "K_hat end")
    print("\n" + " | ".join(hdr))
    for w in windows:
        print(f"{w['from_s']:5.0f}-{w['to_s']:<5.0f} | {w['rms_e']:.3e} | {w['max_abs_e']:.3e} | "
              f"{w['max_abs_u']:6.2f} | {w['rms_xhat1_err']:.2e} | {w['rms_xhat2_err']:.2e} | "
              f"{w['mean_f4']:9.4g} | {w['mean_g4']:9.4g} | {w['mean_sigma_hat']:9.4g} | "
              f"{w['K_hat_end']:.4g}")
    rss = [s["rss_mb"] for s in samples]
    late = [s for s in samples if s["t"] >= 600.0] or samples
    growth = late[-1]["rss_mb"] - late[0]["rss_mb"] if late else math.nan
    span_h = (late[-1]["t"] - late[0]["t"]) / 3600 if len(late) > 1 else math.nan
    print(f"\nRSS: first sample {rss[0]:.1f} MB, from t = {late[0]['t']:.0f} s "
          f"{late[0]['rss_mb']:.1f} MB to {late[-1]['rss_mb']:.1f} MB at t = {late[-1]['t']:.0f} s "
          f"(+{growth:.1f} MB over {span_h:.2f} h); peak {max(s['peak_rss_mb'] for s in samples):.1f}"
          f" MB during the run, {peak_rss_mb():.1f} MB after the summary and window statistics")
    tracking = [s for s in samples if s["t"] > 0.0 and "P_max_eig" in s]
    if tracking:
        print(f"P while tracking ({len(tracking)} samples): eigenvalues in "
              f"[{min(s['P_min_eig'] for s in tracking):.4g}, "
              f"{max(s['P_max_eig'] for s in tracking):.4g}], trace <= "
              f"{max(s['P_trace'] for s in tracking):.4g}; all finite: "
              f"{all(s['P_finite'] and s['xe_finite'] for s in tracking)}; |Theta| in "
              f"[{min(s['theta_norm'] for s in tracking):.5g}, "
              f"{max(s['theta_norm'] for s in tracking):.5g}]")
    run_peak = max(s["peak_rss_mb"] for s in samples)
    print(f"max |u| over the run {summary['metrics'].get('max_abs_u')}")

    result = {"scenario": sc.name, "stop_time": sc.stop_time, "steps": n,
              "status": outcome.status, "message": outcome.message,
              "steps_completed": summary["steps_completed"], "wall_s": wall, "cpu_s": cpu,
              "csv_mb": (out / "result.csv").stat().st_size / 2**20,
              "metrics": summary["metrics"], "windows": windows, "samples": samples,
              "rss_growth_after_600s_mb": growth, "peak_rss_run_mb": run_peak,
              "peak_rss_mb": peak_rss_mb()}
    Path(args.json).write_text(json.dumps(result, indent=1, default=str) + "\n")
    print(f"figures written to {args.json}")
    if not args.out:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 0 if outcome.status == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
