"""First-run figures of ``nfbc run`` (``make bench``): what a user waits for on a one-off run.

Prints, in one run on one machine (medians over ``--repeat`` runs, interleaved so that drift in the
machine's speed affects every case alike):

cold (each run a new ``python -m cosim.cli run`` process, as a user types it):

1. ``nfbc run paper-100s`` whole process, figures included;
2. ``nfbc run paper-100s --no-figures`` whole process;
3. the co-simulation wall of (2) (``summary.json`` ``wall_time_s``: loading, initialisation, 11,000
   steps, recording) against the same in a new process on two pass-through FMUs doing the same
   11,000 steps (recording y and u; and recording as many values of each type as paper-100s), the
   ratio taken within each repetition;
4. the figures alone: (1) - (2);
5. the FMU load: a new process (FMPy imported first, not counted) unpacks, instantiates, sets up,
   initialises and steps once both FMUs of paper-100s, as the run does before its loop; and
   whether it imported scipy (the FMUs ship their scipy results, cosim/build.py);
6. the run's own imports: a new process importing what ``nfbc run`` imports before the FMUs load
   (``cosim.cli``, the scenario schema and binding, the engine, the recorder; FMPy and numpy);

warm (in this process, after a first run that unpacked the FMUs and imported their code):

7. the co-simulation wall of paper-100s and of the y/u floor, and their ratio;
8. ``cosim.engine.figures.make_figures`` on the run directory.

Writes ``benchmarks/first_run.json`` and prints each figure beside the one measured by this script
on the commit before the engine's rework (``benchmarks/first_run_before.json``), when present.
Not a test: figures depend on the machine and its load (the 1-min load average is printed); on a
shared machine the CPU time of each process (user + sys) is printed too, as it depends less on
the load than wall time does.

    .venv/bin/python benchmarks/first_run.py [--repeat N] [--save-before]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench import _build_passthrough, _floor_scenario, _scenario_copy  # noqa: E402

BEFORE = HERE / "first_run_before.json"
AFTER = HERE / "first_run.json"
TARGETS = {"cold_run_figures_s": 1.5, "cold_run_no_figures_s": 0.9,
           "ratio_cold_cosim_to_passthrough": 2.5}


def _nfbc_run(scenario: Path, out: Path, figures: bool) -> dict:
    """One ``nfbc run`` in a new interpreter: its whole wall and its summary's engine wall."""
    cmd = [sys.executable, "-m", "cosim.cli", "run", str(scenario), "--out", str(out), "--quiet"]
    if not figures:
        cmd.append("--no-figures")
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": wall, "cpu_s": cpu, "cosim_s": summary["wall_time_s"],
            "figures": sorted(p.name for p in out.glob("*.png"))}


# a new process: FMPy imported, then both FMUs unpacked, instantiated, initialised, stepped once
_FMU_LOAD = """
import json, sys, time
import fmpy
from fmpy.fmi2 import FMU2Slave
t0, c0 = time.perf_counter(), time.process_time()
slaves = []
for path in sys.argv[1:]:
    unpacked = fmpy.extract(path)
    md = fmpy.read_model_description(unpacked, validate=False)
    s = FMU2Slave(guid=md.guid, unzipDirectory=unpacked,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=md.modelName)
    s.instantiate()
    slaves.append(s)
t1 = time.perf_counter()
for s in slaves:
    s.setupExperiment(startTime=-10.0)
    s.enterInitializationMode()
    s.exitInitializationMode()
for s in slaves:
    s.doStep(-10.0, 0.01)
t2, c2 = time.perf_counter(), time.process_time()
print(json.dumps({"wall_s": t2 - t0, "instantiate_s": t1 - t0, "cpu_s": c2 - c0,
                  "scipy": "scipy" in sys.modules}))
"""

# a new process: what `nfbc run` imports before the FMUs load
_IMPORTS = """
import json, time
t0, c0 = time.perf_counter(), time.process_time()
import cosim.cli, cosim.engine.run, cosim.engine.fmpy_engine, cosim.engine.recorder
import cosim.engine.metrics, cosim.scenarios.binding, cosim.scenarios.schema, fmpy
t1, c1 = time.perf_counter(), time.process_time()
print(json.dumps({"wall_s": t1 - t0, "cpu_s": c1 - c0}))
"""


def _child(code: str, *args: str) -> dict:
    """Run ``code`` in a new interpreter; its JSON line."""
    proc = subprocess.run([sys.executable, "-c", code, *args], cwd=ROOT, capture_output=True,
                          text=True)
    if proc.returncode != 0:
        raise SystemExit(f"child process failed ({proc.returncode}): {proc.stderr.strip()}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _in_process(scenario: str, root: Path, out: Path) -> float:
    """Engine wall of one run in this process (``summary.json`` ``wall_time_s``)."""
    from cosim.engine.run import run
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario

    plan = bind(load_scenario(scenario, root=root))
    outcome, summary = run(plan, out)
    if outcome.status != "ok":
        raise SystemExit(f"{scenario}: {outcome.message}")
    return summary["wall_time_s"]


def _make_figures():
    from cosim.engine.figures import make_figures

    return make_figures


def _stats(xs: list[float]) -> dict:
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "runs": xs}


def measure(repeat: int) -> dict:
    from cosim.build import build_fmus

    res: dict = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                             "load_avg_1min_start": os.getloadavg()[0]},
                 "repeat": repeat}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "project"
        (root / "dist").mkdir(parents=True)
        build_fmus(root / "dist", ("plant", "controller"), package=False)
        echo = _build_passthrough(tmp / "echo")
        paper = _scenario_copy("paper-100s", root, tmp / "paper-100s.toml")
        floor = _floor_scenario(tmp / "floor.toml", echo, False, root)
        wide = _floor_scenario(tmp / "floor_wide.toml", echo, True, root)

        cases = {"figures": (paper, True), "no_figures": (paper, False),
                 "floor": (floor, False), "floor_wide": (wide, False)}
        runs: dict[str, list[dict]] = {k: [] for k in cases}
        for key, (scen, figs) in cases.items():      # unmeasured: warms the OS file cache
            _nfbc_run(scen, tmp / f"warmup-{key}", figs)
        fmus = [str(root / "dist" / "NeuroFuzzyController.fmu"),
                str(root / "dist" / "FlexibleJointPlant.fmu")]
        loads, imports = [], []
        for i in range(repeat):
            for key, (scen, figs) in cases.items():
                runs[key].append(_nfbc_run(scen, tmp / f"{key}-{i}", figs))
            loads.append(_child(_FMU_LOAD, *fmus))
            imports.append(_child(_IMPORTS))
        res["cold_fmu_load_s"] = _stats([r["wall_s"] for r in loads])
        res["cold_fmu_load_cpu_s"] = _stats([r["cpu_s"] for r in loads])
        res["cold_fmu_instantiate_s"] = _stats([r["instantiate_s"] for r in loads])
        res["fmu_load_imports_scipy"] = any(r["scipy"] for r in loads)
        res["cold_imports_s"] = _stats([r["wall_s"] for r in imports])
        res["cold_imports_cpu_s"] = _stats([r["cpu_s"] for r in imports])
        res["bytecode_written"] = not sys.flags.dont_write_bytecode
        res["figures_drawn"] = runs["figures"][0]["figures"]
        res["cold_run_figures_s"] = _stats([r["wall_s"] for r in runs["figures"]])
        res["cold_run_no_figures_s"] = _stats([r["wall_s"] for r in runs["no_figures"]])
        res["cold_run_figures_cpu_s"] = _stats([r["cpu_s"] for r in runs["figures"]])
        res["cold_run_no_figures_cpu_s"] = _stats([r["cpu_s"] for r in runs["no_figures"]])
        res["cold_floor_process_cpu_s"] = _stats([r["cpu_s"] for r in runs["floor"]])
        res["cold_figures_s"] = _stats([a["wall_s"] - b["wall_s"] for a, b in
                                        zip(runs["figures"], runs["no_figures"])])
        res["cold_cosim_s"] = _stats([r["cosim_s"] for r in runs["no_figures"]])
        res["cold_floor_process_s"] = _stats([r["wall_s"] for r in runs["floor"]])
        res["cold_floor_cosim_s"] = _stats([r["cosim_s"] for r in runs["floor"]])
        res["cold_floor_wide_cosim_s"] = _stats([r["cosim_s"] for r in runs["floor_wide"]])
        res["ratio_cold_cosim_to_passthrough"] = _stats(
            [a["cosim_s"] / b["cosim_s"] for a, b in zip(runs["no_figures"], runs["floor"])])
        res["ratio_cold_cosim_to_passthrough_same_traffic"] = _stats(
            [a["cosim_s"] / b["cosim_s"] for a, b in zip(runs["no_figures"], runs["floor_wide"])])

        # warm: this process, after a first run of each
        warm_dir = tmp / "warm"
        _in_process(str(paper), root, warm_dir / "first-paper")
        _in_process(str(floor), root, warm_dir / "first-floor")
        paper_w, floor_w, figs_w = [], [], []
        make_figures = _make_figures()
        for i in range(repeat):
            paper_w.append(_in_process(str(paper), root, warm_dir / f"paper-{i}"))
            floor_w.append(_in_process(str(floor), root, warm_dir / f"floor-{i}"))
            t0 = time.perf_counter()
            make_figures(warm_dir / f"paper-{i}")
            figs_w.append(time.perf_counter() - t0)
        res["warm_cosim_s"] = _stats(paper_w)
        res["warm_floor_cosim_s"] = _stats(floor_w)
        res["ratio_warm_cosim_to_passthrough"] = _stats([a / b for a, b in zip(paper_w, floor_w)])
        res["warm_figures_s"] = _stats(figs_w)
    res["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    return res


ROWS = [
    ("cold_run_figures_s", "nfbc run paper-100s, new process, figures included", "s"),
    ("cold_run_no_figures_s", "nfbc run paper-100s --no-figures, new process", "s"),
    ("cold_figures_s", "  of which figures (difference of the two)", "s"),
    ("cold_run_figures_cpu_s", "  CPU (user + sys) of the run with figures", "s"),
    ("cold_run_no_figures_cpu_s", "  CPU (user + sys) of the run without figures", "s"),
    ("cold_floor_process_cpu_s", "  CPU (user + sys) of the y/u floor's whole process", "s"),
    ("cold_cosim_s", "  co-simulation wall (summary wall_time_s), new process", "s"),
    ("cold_floor_cosim_s", "  floor: 2 pass-through FMUs, y/u recorded, new process", "s"),
    ("cold_floor_wide_cosim_s", "  floor: 2 pass-through FMUs, same traffic, new process", "s"),
    ("cold_floor_process_s", "  floor whole process (y/u)", "s"),
    ("ratio_cold_cosim_to_passthrough", "ratio co-simulation / y-u floor, new processes", ""),
    ("ratio_cold_cosim_to_passthrough_same_traffic", "ratio co-simulation / same-traffic floor",
     ""),
    ("cold_fmu_load_s", "FMU load, both: unpack, instantiate, initialise, 1 step", "s"),
    ("cold_fmu_instantiate_s", "  of which unpacking and instantiating", "s"),
    ("cold_fmu_load_cpu_s", "  CPU (user + sys) of the FMU load", "s"),
    ("cold_imports_s", "nfbc run's imports before the FMUs (cosim, FMPy, numpy)", "s"),
    ("cold_imports_cpu_s", "  CPU (user + sys) of those imports", "s"),
    ("warm_cosim_s", "warm in-process co-simulation wall", "s"),
    ("warm_floor_cosim_s", "warm in-process y/u floor", "s"),
    ("ratio_warm_cosim_to_passthrough", "ratio warm co-simulation / warm floor", ""),
    ("warm_figures_s", "make_figures in-process (warm)", "s"),
]


def report(res: dict, before: dict | None) -> None:
    m = res["machine"]
    print(f"first run figures: python {m['python']}, {m['cpus']} CPUs, load average (1 min) "
          f"{m['load_avg_1min_start']:.2f} at start, {m['load_avg_1min_end']:.2f} at end; "
          f"median (min-max) of {res['repeat']} runs")
    head = f"{'figure':60s} {'now':>22s}"
    if before:
        head += f" {'before':>10s}"
    print(head + f" {'target':>8s}")
    for key, label, unit in ROWS:
        s = res.get(key)
        if s is None:                  # a figure this script did not measure then
            continue
        line = f"{label:60s} {s['median']:8.3f}{unit:1s} ({s['min']:.2f}-{s['max']:.2f})"
        if before:
            b = before.get(key)
            line += f" {b['median']:9.3f}{unit:1s}" if b else f" {'-':>10s}"
        tgt = TARGETS.get(key)
        line += f" {'<= ' + format(tgt, 'g'):>8s}" if tgt is not None else ""
        print(line)
    print("figures drawn: " + ", ".join(res["figures_drawn"]))
    if "fmu_load_imports_scipy" in res:
        print(f"the FMU load imported scipy: {'yes' if res['fmu_load_imports_scipy'] else 'no'}; "
              "the project's own modules' bytecode "
              + ("is cached as usual" if res["bytecode_written"] else
                 "is not written (PYTHONDONTWRITEBYTECODE or -B: they are compiled in every "
                 "process, as a cached install would not)"))
    if before:
        print(f"before: measured by this script on {before.get('commit', '?')} (load average "
              f"{before['machine']['load_avg_1min_start']:.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--save-before", action="store_true",
                    help=f"write the figures to {BEFORE.name} (the reference printed beside)")
    args = ap.parse_args(argv)
    res = measure(args.repeat)
    try:
        res["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                       capture_output=True, text=True).stdout.strip() or None
    except OSError:
        res["commit"] = None
    before = None
    if BEFORE.exists() and not args.save_before:
        before = json.loads(BEFORE.read_text())
    report(res, before)
    out = BEFORE if args.save_before else AFTER
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
