"""Performance figures of the controller, its FMU and the co-simulation (``make bench``).

Prints, in one run on one machine, medians over repeated runs of:

1. the controller core's step (y_k -> u_k) in us, while tracking and while commissioning, with a
   per-part breakdown (filters, regression, change test, RLS, observer, identified system, control
   law), with the compiled kernel (timed inside it) and with the numpy path;
2. the controller FMU's step under FMPy (setReal y, doStep, getReal u) in us, tracking (and
   commissioning);
3. the floor: the same round trip on a trivial pass-through pythonfmu FMU built here;
4. the paper 100-s scenario co-simulated from the two FMUs, wall time including loading (instantiation
   and initialisation; also the first run in the process, which unpacks and imports, and a run in a
   new interpreter), through FMPy and through libcosim, as a real-time factor (simulated s per wall s);
5. the ratio of (4) to the same number of steps on two pass-through FMUs (the FMU boundary's limit):
   a floor recording only y and u, a floor recording as many values as paper-100s, and paper-100s
   recording only y and u against the first (like for like both ways).

and writes them to ``benchmarks/results.json``. Not a test: figures depend on the machine and its load.
The co-simulations (4, 5) are given in wall time and in CPU time (user + sys of the process, less
sensitive to a shared machine's load), with the 1-min load average at the start and the end.

    .venv/bin/python benchmarks/bench.py [--repeat N] [--cosim-repeat N] [--quick]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))


def _median_us(fn, n: int, repeat: int) -> float:
    """Median over ``repeat`` blocks of the per-call time of ``fn`` called ``n`` times [us]."""
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(out)


def core_step(repeat: int, use_kernel: bool) -> dict:
    """Per-step cost on the recorded closed-loop measurements of scenario (b): in tracking (the
    headline figure) and while commissioning (26 consequents adapting instead of 6)."""
    from fmu_src.core.config_file import default_config
    from fmu_src.core.stack import Controller

    ys = np.load(ROOT / "tests/core/data/reference_trajectories.npz")["b_y"]
    ctrl = Controller(default_config(), use_kernel=use_kernel)
    state = ctrl.initial_state()
    k_comm, k0 = 300, ctrl.n_comm + 200
    block = 200
    snapshots = {}
    for k in range(k0):
        if k == k_comm:
            snapshots["commissioning"] = state.copy()
        ctrl.step(state, ys[k])
    snapshots["tracking"] = state.copy()
    starts = {"commissioning": k_comm, "tracking": k0}

    def run_block(phase):
        s = snapshots[phase].copy()
        for k in range(starts[phase], starts[phase] + block):
            ctrl.step(s, ys[k])
    out = {"kernel": ctrl.fast is not None}
    for phase in ("tracking", "commissioning"):
        out[f"{phase}_step_us"] = _median_us(lambda: run_block(phase), 1, repeat) / block
    out["step_us"] = out["tracking_step_us"]
    if ctrl.fast is not None:
        for phase in ("tracking", "commissioning"):
            ctrl.fast.profile(True)
            for _ in range(repeat):
                run_block(phase)
            parts = ctrl.fast.timings()
            ctrl.fast.profile(False)
            parts["Python side (checks, scalars in/out, call)"] = \
                out[f"{phase}_step_us"] - sum(parts.values())
            out[f"{phase}_parts_us"] = parts
        out["parts_us"] = out["tracking_parts_us"]
        return out

    # numpy path: each part on a copy of the same tracking state
    s = snapshots["tracking"].copy()
    y, u = float(ys[k0]), s.u
    T, cfg = ctrl.config.T, ctrl.config
    F, g1 = ctrl._model(s.theta)
    parts = {}
    work = s.copy()
    parts["filters (2 SVF)"] = _median_us(
        lambda: (ctrl.svf_y.advance(work.wy, work.y_prev, y), ctrl.svf_u.advance(work.wu, u, u)),
        200, repeat)
    parts["identifier (regression + change test + RLS)"] = _median_us(
        lambda: ctrl._rls_filter(s.copy(), y), 200, repeat) - _median_us(lambda: s.copy(), 200, repeat)
    parts["observer (12), 4 RK4 sub-steps"] = _median_us(
        lambda: ctrl.observer.advance(s.xe.copy(), s.y_prev, y, u, T, F, g1), 50, repeat)
    parts["identified system (4)"] = _median_us(
        lambda: ctrl._advance_identified_system(s.copy(), u, F), 100, repeat) \
        - _median_us(lambda: s.copy(), 200, repeat)
    yd = ctrl.reference.derivatives(s.wr, 10.0)
    th = {mdl.i: t for mdl, t in zip(ctrl.models, s.theta)}
    parts["control law (13)-(15)"] = _median_us(
        lambda: ctrl.backstepping.control(s.xe[:4], 0.0, yd, th, s.K.copy(), s.mem.copy(),
                                          s.cf.copy()), 200, repeat)
    parts["state copy (failed steps leave the state untouched)"] = _median_us(lambda: s.copy(), 200, repeat)
    out["parts_us"] = parts
    return out


def _build_passthrough(out: Path) -> dict[str, Path]:
    from pythonfmu.builder import FmuBuilder

    return {f"{kind}_{name}": Path(FmuBuilder.build_FMU(
                HERE / "passthrough" / f"nfbc_bench_{kind}_{name}.py", dest=out))
            for kind in ("echo", "wide") for name in ("ctrl", "plant")}


def _floor_scenario(path: Path, echo: dict, wide: bool, project: Path) -> Path:
    """The pass-through floor of paper-100s: same steps and connections; with ``wide``, also the
    same recorded traffic (each recorded Real/Integer of an FMU read from a pass-through output of
    that type), else only plant.y and controller.u."""
    from cosim.scenarios.schema import load_scenario
    from fmpy import read_model_description

    record = ['"plant.y"', '"controller.u"']
    if wide:
        sc = load_scenario("paper-100s", root=project)
        types = {}
        for f in sc.fmus:
            md = read_model_description(str(f.path))
            types[f.name] = {v.name: v.type for v in md.modelVariables}
        count = {"Real": 0, "Integer": 0}
        record = []
        for inst, var in sc.record.variables:
            if (inst, var) in (("plant", "y"), ("controller", "u")):
                record.append(f'"{inst}.{var}"')
                continue
            kind = types[inst][var]
            key = f"{inst}{kind}"
            count[key] = count.get(key, 0) + 1
            record.append(f'"{inst}.{"r" if kind == "Real" else "i"}[{count[key]}]"')
    kind = "wide" if wide else "echo"
    path.write_text(f"""description = "benchmark floor: two pass-through FMUs"
start_time = -10.0
stop_time = 100.0
step = 0.01
order = ["controller", "plant"]
connections = [{{ from = "plant.y", to = "controller.y" }}, {{ from = "controller.u", to = "plant.u" }}]
[fmus.controller]
path = "{echo[f'{kind}_ctrl']}"
[fmus.plant]
path = "{echo[f'{kind}_plant']}"
[record]
variables = [{", ".join(record)}]
""")
    return path


def fmu_round_trip(fmu: Path, repeat: int, n: int = 2000, start: float = -10.0,
                   warm: int = 1200) -> float:
    """setReal(y), doStep, getReal(u) on one instance under FMPy [us], after ``warm`` steps (by
    default past the controller's commissioning: the figure is for tracking)."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = extract(str(fmu))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
    slave.instantiate()
    slave.setupExperiment(startTime=start)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    t = [start]
    h = 0.01
    yv, uv = [vr["y"]], [vr["u"]]

    # the closed loop's own measurements (scenario b, recorded): the FMU does the work it does in a loop
    ys = np.load(ROOT / "tests/core/data/reference_trajectories.npz")["b_y"]
    k = [0]

    def one():
        slave.setReal(yv, [float(ys[k[0] % len(ys)])])
        k[0] += 1
        slave.doStep(t[0], h)
        slave.getReal(uv)
        t[0] += h
    for _ in range(warm):
        one()
    result = _median_us(lambda: [one() for _ in range(n // 10)], 1, repeat) / (n // 10)
    slave.terminate()
    slave.fmi2FreeInstance(slave.component)
    return result


def cosim_wall(scenario: str, root: Path, engine: str, fmus: dict | None = None) -> dict:
    """Wall time of one co-simulation from the FMU files (binding, loading, stepping, recording)."""
    from cosim.engine.run import run
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario

    t0, c0 = time.perf_counter(), time.process_time()
    sc = load_scenario(scenario, root=root)
    algorithm = "jacobi" if engine == "libcosim" else None
    plan = bind(sc, algorithm) if algorithm else bind(sc)
    with tempfile.TemporaryDirectory() as d:
        outcome, summary = run(plan, Path(d), engine=engine)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    simulated = sc.stop_time - sc.start_time
    return {"wall_s": wall, "cpu_s": cpu, "steps": sc.n_steps, "simulated_s": simulated,
            "real_time_factor": simulated / wall, "status": outcome.status}


def _scenario_copy(scenario: str, root: Path, dest: Path, record: list[str] | None = None) -> Path:
    """A shipped scenario written to ``dest`` with its FMU paths on the FMUs built into
    ``root/dist`` for this benchmark (and, with ``record``, recording only those variables)."""
    import re

    text = (ROOT / "cosim" / "scenarios" / f"{scenario}.toml").read_text()
    if record is not None:
        listed = ", ".join(f'"{name}"' for name in record)
        text = re.sub(r"\[record\]\nvariables = \[.*?\]\n", f"[record]\nvariables = [{listed}]\n",
                      text, flags=re.S)
    dest.write_text(text.replace('path = "dist/', f'path = "{root / "dist"}/'))
    return dest


def cosim_fresh_process(scenario: str, root: Path) -> dict:
    """Wall time of ``nfbc run`` of one scenario in a new interpreter: start-up, imports (numpy,
    scipy, FMPy), FMU loading, the run and its result files, as a user's one-off run costs."""
    import subprocess

    import resource

    with tempfile.TemporaryDirectory() as d:
        file = _scenario_copy(scenario, root, Path(d) / f"{scenario}.toml")
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(file), "--out",
                               str(Path(d) / "run"), "--quiet", "--no-figures"], cwd=ROOT,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "status": "ok" if proc.returncode == 0 else
            f"failed: {proc.stderr.strip().splitlines()[-1:] or proc.returncode}"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="skip the libcosim co-simulation")
    ap.add_argument("--cosim-repeat", type=int, default=5,
                    help="repetitions of each FMPy co-simulation (interleaved)")
    args = ap.parse_args(argv)
    from cosim.build import build_fmus

    res = {"machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                       "load_avg_1min": os.getloadavg()[0]}}
    print(f"load average (1 min) {os.getloadavg()[0]:.2f}")
    print("1. controller core step (median)")
    for use_kernel in (True, False):
        r = core_step(args.repeat, use_kernel)
        key = "core_kernel" if use_kernel else "core_numpy"
        res[key] = r
        print(f"   {'compiled kernel' if r['kernel'] else 'numpy path     '}: "
              f"{r['tracking_step_us']:8.1f} us/step tracking, "
              f"{r['commissioning_step_us']:8.1f} us/step commissioning")
        for phase in ("tracking", "commissioning"):
            parts = r.get(f"{phase}_parts_us")
            if parts is None and phase == "tracking":
                parts = r["parts_us"]
            if parts is None:
                continue
            print(f"      {phase}:")
            for part, us in parts.items():
                print(f"        {part:53s} {us:8.1f} us")
    res["speedup_kernel_vs_numpy"] = res["core_numpy"]["step_us"] / res["core_kernel"]["step_us"]
    print(f"   kernel / numpy path: {res['speedup_kernel_vs_numpy']:.1f}x faster")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "project"
        (root / "dist").mkdir(parents=True)
        built = build_fmus(root / "dist", ("plant", "controller"))
        echo = _build_passthrough(tmp / "echo")
        print("2. controller FMU round trip under FMPy (setReal y, doStep, getReal u)")
        res["fmu_controller_us"] = fmu_round_trip(built["controller"], args.repeat)
        res["fmu_controller_commissioning_us"] = fmu_round_trip(built["controller"], args.repeat,
                                                                 n=1000, warm=200)
        print(f"   {res['fmu_controller_us']:8.1f} us tracking, "
              f"{res['fmu_controller_commissioning_us']:8.1f} us commissioning")
        print("3. floor: pass-through pythonfmu FMU, same round trip")
        res["fmu_passthrough_us"] = fmu_round_trip(echo["echo_ctrl"], args.repeat)
        print(f"   {res['fmu_passthrough_us']:8.1f} us")
        # 4 and 5: the FMPy co-simulations, interleaved and repeated (the machine's speed drifts;
        # a ratio is taken within each repetition, between runs made back to back)
        yu = _scenario_copy("paper-100s", root, tmp / "paper-100s-yu.toml",
                            record=["plant.y", "controller.u"])
        cases = {"cosim_fmpy": "paper-100s",
                 "cosim_passthrough": str(_floor_scenario(tmp / "floor.toml", echo, False, root)),
                 "cosim_passthrough_same_traffic": str(_floor_scenario(tmp / "floor_wide.toml", echo,
                                                                      True, root)),
                 "cosim_fmpy_recording_y_u": str(yu)}
        runs = {key: [] for key in cases}
        # the first run of each in this process also unpacks its FMUs and imports their code
        cold = {key: cosim_wall(scen, root, "fmpy")["wall_s"] for key, scen in cases.items()}
        for _ in range(args.cosim_repeat):
            for key, scen in cases.items():
                runs[key].append(cosim_wall(scen, root, "fmpy"))
        for key, rs in runs.items():
            walls = [r["wall_s"] for r in rs]
            res[key] = {**rs[0], "wall_s": statistics.median(walls), "wall_s_runs": walls,
                        "cpu_s": statistics.median(r["cpu_s"] for r in rs),
                        "wall_s_first_in_process": cold[key],
                        "real_time_factor": rs[0]["simulated_s"] / statistics.median(walls),
                        "status": ",".join(sorted({r["status"] for r in rs}))}

        def ratio(num: str, den: str) -> dict:
            per = [a["wall_s"] / b["wall_s"] for a, b in zip(runs[num], runs[den])]
            cpu = [a["cpu_s"] / b["cpu_s"] for a, b in zip(runs[num], runs[den])]
            return {"median": statistics.median(per), "min": min(per), "max": max(per),
                    "cpu_median": statistics.median(cpu)}

        print(f"4. paper-100s from the two FMUs, wall including loading (median of "
              f"{args.cosim_repeat} runs)")
        r = res["cosim_fmpy"]
        print(f"   fmpy    : {r['wall_s']:6.2f} s for {r['steps']} steps ({r['simulated_s']:.0f} s "
              f"simulated): x{r['real_time_factor']:.1f} real time, CPU {r['cpu_s']:.2f} s, "
              f"{r['status']} "
              f"(runs {min(r['wall_s_runs']):.2f}-{max(r['wall_s_runs']):.2f} s; the first in this "
              f"process, unpacking the FMUs and importing their code: {r['wall_s_first_in_process']:.2f} s)")
        if not args.quick:
            r = res["cosim_libcosim"] = cosim_wall("paper-100s", root, "libcosim")
            print(f"   libcosim: {r['wall_s']:6.2f} s for {r['steps']} steps "
                  f"({r['simulated_s']:.0f} s simulated): x{r['real_time_factor']:.1f} real time, "
                  f"{r['status']}")
        r = res["cosim_fmpy_fresh_process"] = cosim_fresh_process("paper-100s", root)
        print(f"   fmpy, a new process (`nfbc run`, imports included): {r['wall_s']:6.2f} s "
              f"(CPU {r['cpu_s']:.2f} s), {r['status']}")
        print("5. the same number of steps on two pass-through FMUs (FMPy; ratios within each "
              "repetition: median, min-max)")
        for key, what, num, den in (
                ("ratio_cosim_to_passthrough", "paper-100s / floor recording plant.y and controller.u",
                 "cosim_fmpy", "cosim_passthrough"),
                ("ratio_cosim_to_passthrough_same_traffic", "paper-100s / floor recording as many "
                 "values of each type as paper-100s", "cosim_fmpy", "cosim_passthrough_same_traffic"),
                ("ratio_cosim_recording_y_u_to_passthrough", "paper-100s recording only plant.y and "
                 "controller.u / the y-u floor", "cosim_fmpy_recording_y_u", "cosim_passthrough")):
            q = res[key] = ratio(num, den)
            print(f"   {what}: {q['median']:.2f} ({q['min']:.2f}-{q['max']:.2f}); in CPU time "
                  f"{q['cpu_median']:.2f}; floor {res[den]['wall_s']:.2f} s (CPU "
                  f"{res[den]['cpu_s']:.2f} s)")
        if not args.quick:       # libcosim's own floor: its stepping of two pythonfmu FMUs
            r = res["cosim_passthrough_libcosim"] = cosim_wall(cases["cosim_passthrough"], root,
                                                               "libcosim")
            q = res["ratio_cosim_to_passthrough_libcosim"] = \
                res["cosim_libcosim"]["wall_s"] / r["wall_s"]
            print(f"   libcosim: {r['wall_s']:6.2f} s for the y/u floor; ratio paper-100s / floor "
                  f"= {q:.2f}")
    res["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    print(f"load average (1 min) at the end {os.getloadavg()[0]:.2f}")
    out = HERE / "results.json"
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"written {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
