"""Figures of the sampled controller at other sample periods and communication steps.

Prints (docs/design.md "Sample period", docs/fmu-hosting.md "Behaviour a master can rely on"):

1. the configurable sample period T: RMS e of scenario a (0-40 s) and b (50-100 s) at T = 0.01,
   0.005, 0.002, 0.001 s in the in-process simulator (compiled kernel), without the
   re-discretisation of the per-sample parameters for comparison, and the periods refused;
2. the same through the FMUs and the FMPy master (``nfbc run`` with ``--set controller.T=T
   --step T``);
3. master steps h = T/n with T = 0.01 s (the samples of h = T: identical metrics);
4. coarse steps h = n T (open loop: y interpolated between the communication points, u held) in
   closed loop with the plant FMU: when the loop diverges.

Run from the project root after ``nfbc build`` (``make demo`` builds dist/)::

    .venv/bin/python benchmarks/sample_period.py [--quick]

``--quick`` skips part 2 (the FMU runs at T = 1 ms take about a minute).
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cosim.engine import metrics  # noqa: E402
from cosim.simulate import simulate  # noqa: E402
from fmu_src.core.configs import T_REF  # noqa: E402
from fmu_src.core.config_file import default_config  # noqa: E402
from fmu_src.core.errors import ConfigError  # noqa: E402

WINDOWS = {"a": (0.0, 40.0), "b": (50.0, 100.0)}
PERIODS = (0.01, 0.005, 0.002, 0.001)


def _rms(t, e, lo, hi):
    m = (t >= lo - 1e-9) & (t <= hi + 1e-9)
    return metrics.rms(e[m]) if m.any() else math.nan


def _outcome(r) -> str:
    if r["status"] != "ok":
        return f"{r['status']}: {r['message'][:60]}"
    return f"ok, RMS {_rms(r['t'], r['y'] - r['y_d'], *WINDOWS['a']):.5f}"


def in_process() -> None:
    print("1. sample period T, in-process (kernel): RMS e [rad] of scenario a (0-40 s) / b (50-100 s)")
    d = default_config()
    for T in PERIODS:
        row = []
        for sc in ("a", "b"):
            t0 = time.perf_counter()
            r = simulate(sc, d.with_parameters({"T": T}))
            rms = _rms(r["t"], r["y"] - r["y_d"], *WINDOWS[sc]) if r["status"] == "ok" else math.nan
            row.append(f"{sc}: {rms:.5f} ({r['status']}, max|u| {np.nanmax(np.abs(r['u'])):.1f}, "
                       f"{time.perf_counter() - t0:.1f} s)")
        print(f"   T = {T:<6g} " + "   ".join(row))
    print("   without re-discretising lam, P0, p_min, p_max, ... (the per-sample values of 0.01 s):")
    for T in PERIODS[1:]:
        q = T / T_REF
        undone = {"T": T, "lam": d.lam ** (1 / q), "track_lam": d.track_lam ** (1 / q),
                  **{k: getattr(d, k) / q for k in ("P0", "p_min", "p_max", "track_P0",
                                                    "track_p_min", "track_p_max", "change_P0")}}
        r = simulate("a", d.with_parameters(undone))
        print(f"   T = {T:<6g} a: {_outcome(r)}")
    for values in ({"T": 0.0125}, {"T": 0.02}, {"T": 0.02, "eta": 0.02},
                   {"T": 0.04, "eta": 0.04}, {"T": 0.05, "eta": 0.05},
                   {"T": 0.05, "eta": 0.05, **{f"c[{i}]": 15.0 for i in range(1, 5)}}):
        label = ", ".join(f"{k}={v}" for k, v in values.items() if not k.startswith("c[")) + \
            (", c=15" if "c[1]" in values else "")
        try:
            cfg = d.with_parameters(values)
        except ConfigError as exc:
            # measure what the refusal prevents, with the check bypassed
            cfg = None
            why = str(exc).split(":", 1)[1].split("(")[0].strip()
        if cfg is None:
            from fmu_src.core import configs as C
            saved = C.ControllerConfig._check_sample_period
            C.ControllerConfig._check_sample_period = lambda self: None
            try:
                cfg = d.with_parameters(values)
            finally:
                C.ControllerConfig._check_sample_period = saved
            r = simulate("a", cfg)
            print(f"   {label:<22} refused ({why}); bypassed: a {_outcome(r)}")
        else:
            r = simulate("a", cfg)
            print(f"   {label:<22} accepted: a {_outcome(r)}")


def _nfbc(scenario: str, sets: list[str], step: float | None, out: Path) -> dict:
    from cosim.engine.run import run
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario, parse_set, with_overrides

    sc = with_overrides(load_scenario(scenario), [parse_set(s) for s in sets], step=step)
    t0 = time.perf_counter()
    outcome, summary = run(bind(sc), out)
    summary["wall"] = time.perf_counter() - t0
    return summary


def through_fmus() -> None:
    print("2. sample period T through the FMUs (FMPy master, h = T): RMS e over 0-40 s of "
          "paper-payload / last 50 s of paper-100s")
    with tempfile.TemporaryDirectory() as tmp:
        for T in PERIODS:
            cells = []
            for sc, key in (("paper-payload", "rms_e"), ("paper-100s", "rms_e_last_50s")):
                s = _nfbc(sc, [f"controller.T={T}"], T, Path(tmp) / f"{sc}-{T}")
                cells.append(f"{sc}: {s['metrics'][key]:.5f} ({s['status']}, {s['steps']} steps, "
                             f"{s['wall']:.1f} s)")
            print(f"   T = {T:<6g} " + "   ".join(cells))


def finer_steps() -> None:
    print("3. master step h = T/n, T = 0.01 s (paper-payload): metrics at the sample instants")
    with tempfile.TemporaryDirectory() as tmp:
        for h in (0.01, 0.005, 0.002, 0.001):
            s = _nfbc("paper-payload", [], h, Path(tmp) / f"h{h}")
            m = s["metrics"]
            print(f"   h = {h:<6g} {s['status']}, {s['steps']} steps, RMS e {m['rms_e']!r}, max|u| "
                  f"{m['max_abs_u']!r}, {s['wall']:.1f} s")


def coarse_steps() -> None:
    """Closed loop of the FMUs at h = n T through FMPy (nfbc refuses it): when it diverges."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    print("4. master step h = n T (open loop: y interpolated between communication points, u "
          "held), controller and plant FMUs, scenario b from -10 s")
    dist = ROOT / "dist"

    def load(name, inst):
        path = dist / f"{name}.fmu"
        md = read_model_description(str(path))
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(path)),
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=inst)
        fmu.instantiate()
        fmu.setupExperiment(startTime=-10.0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        return fmu, {v.name: v.valueReference for v in md.modelVariables}

    for n in (1, 2, 5):
        c, cv = load("NeuroFuzzyController", f"c{n}")
        p, pv = load("FlexibleJointPlant", f"p{n}")
        h = n * 0.01
        end, worst, status = None, 0.0, "ok (40 s)"
        for k in range(int(round(50.0 / h))):
            t = -10.0 + k * h
            y = p.getReal([pv["y"]])[0]
            c.setReal([cv["y"]], [y])
            try:
                c.doStep(t, h)
            except Exception:
                status = f"controller discarded the step at t = {t:.2f} s"
                break
            yd = c.getReal([cv["y_d"]])[0]
            if t >= 0:
                worst = max(worst, abs(y - yd))
            p.setReal([pv["u"]], c.getReal([cv["u"]]))
            p.doStep(t, h)
            if abs(y) > 20.0:
                status = f"diverged at t = {t:.2f} s (|y| > 20 rad)"
                break
        print(f"   h = {n} T: {status}; max |y - y_d| over tracking until then {worst:.3g} rad")
        for f in (c, p):
            f.terminate()
            f.freeInstance()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="skip the FMU runs of part 2")
    args = ap.parse_args(argv)
    in_process()
    if not args.quick:
        through_fmus()
    finer_steps()
    coarse_steps()
    return 0


if __name__ == "__main__":
    sys.exit(main())
