"""Wall time of one 16-run study on a LocalCluster of 1 and of 2 worker processes.

    .venv/bin/python benchmarks/sweep_scaling.py [--stop-time T] [--workers 1 2] [--keep DIR]

The study: scenario (a) (``paper-payload``, commissioning from -10 s, by default to its stop time of
40 s), on a 4 x 4 grid of payload mass and spring stiffness, with FMUs freshly built into a temporary
directory. For each worker count a new cluster is started and its workers are warmed up (Python
imports only, no FMU), then the study is timed from submission to the last result; cluster
start-up is reported separately. The runs of every worker count must give identical rows.

Not a test: the figures depend on the machine and on what else runs on it.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

STUDY = """
description = "scaling benchmark: 4 x 4 grid on scenario (a)"
scenario = "{scenario}"
stop_time = {stop_time}
timeout = 900.0
[grid]
"plant.m_p" = [1.0, 2.0, 3.0, 4.0]
"plant.k" = {{ values = [0.75, 1.0, 1.25, 1.5], relative = true }}
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stop-time", type=float, default=40.0, metavar="T",
                   help="stop time of each run [s] (default 40: the whole scenario (a), "
                        "50 s simulated per run)")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2], metavar="N")
    p.add_argument("--keep", type=Path, default=None, metavar="DIR",
                   help="keep the study directories here (default: a temporary directory)")
    args = p.parse_args(argv)

    from distributed import Client, LocalCluster

    from cosim.build import build_fmus
    from cosim.scenarios.schema import SCENARIO_DIR
    from cosim.study.execution import run_study
    from cosim.study.outputs import read_journal
    from cosim.study.schema import load_study
    from cosim.study.worker import probe

    work = Path(tempfile.mkdtemp(prefix="nfbc-bench-")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    fmus = build_fmus(work / "dist", ("plant", "controller"))
    text = (SCENARIO_DIR / "paper-payload.toml").read_text(encoding="utf-8")
    text = text.replace('"dist/NeuroFuzzyController.fmu"', f'"{fmus["controller"]}"')
    text = text.replace('"dist/FlexibleJointPlant.fmu"', f'"{fmus["plant"]}"')
    scenario = work / "scenario.toml"
    scenario.write_text(text, encoding="utf-8")
    study_file = work / "scaling.toml"
    study_file.write_text(STUDY.format(scenario=scenario, stop_time=args.stop_time),
                          encoding="utf-8")
    study = load_study(study_file)
    print(f"{study.n_runs} runs of {study.name}, stop time {args.stop_time:g} s "
          f"({(args.stop_time + 10.0) / 0.01:.0f} steps each); {os.cpu_count()} cores; "
          f"load average {os.getloadavg()[0]:.2f} before the start")

    results = {}
    for n in args.workers:
        t0 = time.perf_counter()
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=":0", silence_logs=logging.ERROR)
        client = Client(cluster)
        client.wait_for_workers(n)
        client.run(probe)  # imports on every worker, outside the timed part
        t_ready = time.perf_counter()
        try:
            out = work / f"workers-{n}"
            agg = run_study(study, out, scheduler=cluster.scheduler_address, progress=False,
                            figures=False)
        finally:
            t_done = time.perf_counter()
            client.close()
            cluster.close()
        recs = sorted(read_journal(out / "runs.jsonl"), key=lambda r: r["index"])
        rows = [(r["run_id"], r["status"], {k: v for k, v in r["metrics"].items()
                                            if k != "real_time_factor"}) for r in recs]
        results[n] = {"study_s": t_done - t_ready, "startup_s": t_ready - t0, "rows": rows,
                      "counts": agg["status_counts"],
                      "run_s": sum(r["wall_time_s"] or 0.0 for r in recs),
                      "cpu_s": sum(r["cpu_time_s"] or 0.0 for r in recs)}
        print(f"  {n} worker(s): study {t_done - t_ready:7.2f} s wall (+ {t_ready - t0:.2f} s "
              f"cluster start-up); runs: {results[n]['run_s']:.1f} s wall, "
              f"{results[n]['cpu_s']:.1f} s CPU in total; "
              f"{', '.join(f'{c} {s}' for s, c in agg['status_counts'].items() if c)}; "
              f"load average {os.getloadavg()[0]:.2f}", flush=True)

    base = args.workers[0]
    print()
    print("| workers | study wall [s] | with start-up [s] | speed-up vs "
          f"{base} worker{'s' if base > 1 else ''} |")
    print("|---|---|---|---|")
    for n, r in results.items():
        ratio = results[base]["study_s"] / r["study_s"]
        print(f"| {n} | {r['study_s']:.2f} | {r['study_s'] + r['startup_s']:.2f} | "
              f"{ratio:.2f}x |")
    print("\nruns in parallel on average = total run wall time / study wall time:",
          ", ".join(f"{n} workers {r['run_s'] / r['study_s']:.2f}" for n, r in results.items()))
    print("(a total run wall time that grows with the workers while their CPU time does not means "
          "the cores are shared with other processes)")
    same = all(r["rows"] == results[base]["rows"] for r in results.values())
    print(f"\nrows identical across worker counts: {'yes' if same else 'NO'}")
    if args.keep is None:
        import shutil

        shutil.rmtree(work, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
