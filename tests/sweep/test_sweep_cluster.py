"""Studies on a real LocalCluster (two worker processes) against the project's FMUs."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


from cosim.engine.run import run
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario, with_overrides
from cosim.study.aggregation import flatten_metrics
from cosim.study.execution import run_study
from cosim.study.outputs import read_journal
from cosim.study.schema import load_study

STOP = 0.05  # [s] commissioning from -2 s (see conftest), then 5 samples of tracking


def serial(scenario: Path, stop_time: float, values: dict, out: Path) -> tuple:
    """The same run as `nfbc run SCENARIO --stop-time T --set ...`: in this process, no Dask."""
    sets = [(tuple(name.split(".", 1)), v) for name, v in values.items()]
    sc = with_overrides(load_scenario(scenario), sets, stop_time=stop_time)
    return run(bind(sc), out)


def records_by_values(out: Path) -> list[dict]:
    return sorted(read_journal(out / "runs.jsonl"), key=lambda r: r["index"])


def test_study_on_two_workers_equals_the_serial_runs(cluster, payload_scenario, write_study,
                                                     tmp_path):
    st = write_study("""
        scenario = "{scn}"
        stop_time = {stop}
        [grid]
        "plant.m_p" = [1.0, 2.0, 4.0]
        "plant.k" = { values = [0.75, 1.0], relative = true }
        """, scn=payload_scenario, stop=STOP)
    out = tmp_path / "study"
    agg = run_study(load_study(st), out, scheduler=cluster, progress=False)
    recs = records_by_values(out)
    assert len(recs) == 6 and agg["complete"] and agg["status_counts"]["ok"] == 6
    assert len({r["worker"] for r in recs}) == 2  # both worker processes took runs
    for rec in recs:
        outcome, summary = serial(payload_scenario, STOP, rec["values"], tmp_path / rec["run_id"])
        assert outcome.status == "ok" and rec["status"] == "ok", rec["message"]
        parallel = {k: v for k, v in rec["metrics"].items()
                    if k not in ("real_time_factor", "max_abs_y")}      # (not in summary.json)
        assert parallel == flatten_metrics(summary["metrics"]), rec["values"]  # identical
        assert rec["steps_completed"] == summary["steps_completed"] == 205
        # the worker ran its own copy of the FMU bytes, not the client's file
        run_summary = json.loads((out / "runs" / rec["run_id"] / "summary.json").read_text())
        worker_path = run_summary["fmus"]["plant"]["path"]
        assert "nfbc-fmus" in worker_path and worker_path != str(summary["fmus"]["plant"]["path"])
        assert run_summary["fmus"]["plant"]["sha256"] == summary["fmus"]["plant"]["sha256"]
        # the worker recorded only the summary's columns (its result.csv is not kept): the
        # same summary as the serial run, which recorded all of them
        same = ("status", "steps_completed", "rows", "last_time", "max_abs_y", "y_finite",
                "sample_offsets", "events", "start_values")
        assert {k: run_summary[k] for k in same} == {k: summary[k] for k in same}
        assert run_summary["metrics"] == json.loads(json.dumps(summary["metrics"]))
    k = [r["values"]["plant.k"] for r in recs]
    assert k[:2] == [0.75 * 6.77, 6.77]
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 7 and rows[0].startswith("run_id,index,sample,plant.m_p,plant.k,")
    study = json.loads((out / "study.json").read_text())
    rms = sorted(r["metrics"]["rms_e"] for r in recs)
    assert study["metrics"]["rms_e"]["max"] == rms[-1] == study["worst_case"]["rms_e"]
    assert study["success_rate"] == 1.0 and study["workers"] == 2
    assert (out / "heatmap_rms_e.png").stat().st_size > 10_000


NOISE = """
[[faults]]
connection = "plant.y -> controller.y"
noise_std = 1e-4
"""


def test_noise_seeds_on_two_workers_equal_the_serial_runs(cluster, payload_scenario,
                                                          write_study, tmp_path):
    st = write_study("""
        scenario = "{scn}"
        stop_time = {stop}
        {noise}
        [random]
        samples = 2
        seed = 3
        "faults[0].seed" = { seed = true }
        """, scn=payload_scenario, stop=STOP, noise=NOISE)
    out = tmp_path / "study"
    agg = run_study(load_study(st), out, scheduler=cluster, progress=False)
    recs = records_by_values(out)
    assert agg["status_counts"]["ok"] == 2
    seeds = [r["values"]["faults[0].seed"] for r in recs]
    assert seeds[0] != seeds[1]
    for rec, seed in zip(recs, seeds):
        scn = tmp_path / f"noise-{seed}.toml"  # the same noise, written into a scenario
        scn.write_text(payload_scenario.read_text() + NOISE + f"seed = {seed}\n")
        _, summary = serial(scn, STOP, {}, tmp_path / f"serial-{seed}")
        parallel = {k: v for k, v in rec["metrics"].items()
                    if k not in ("real_time_factor", "max_abs_y")}      # (not in summary.json)
        assert parallel == flatten_metrics(summary["metrics"])
    assert recs[0]["metrics"]["rms_e"] != recs[1]["metrics"]["rms_e"]


def test_failing_runs_are_recorded_and_the_others_finish(cluster, payload_scenario,
                                                        write_study, tmp_path):
    st = write_study("""
        scenario = "{scn}"
        stop_time = 0.3
        [grid]
        "plant.m_p" = [-1.0, 1.0]                 # -1 kg: the plant FMU refuses to initialise
        "controller.L[5]" = [1.0, -5.0]           # L[5] = -5: a non-Hurwitz observer (accepted
                                                  # with as_printed): x_hat blows up at about 0.02 s
        [set]
        "controller.as_printed" = true            # lets L[5] = -5 through (no effect on L[5] = 1)
        """, scn=payload_scenario)
    out = tmp_path / "study"
    agg = run_study(load_study(st), out, scheduler=cluster, progress=False)
    recs = {(r["values"]["plant.m_p"], r["values"]["controller.L[5]"]): r
            for r in read_journal(out / "runs.jsonl")}
    assert agg["complete"] and len(recs) == 4
    ok = recs[(1.0, 1.0)]
    assert ok["status"] == "ok" and ok["steps_completed"] == 230
    _, summary = serial(payload_scenario, 0.3, {**ok["values"], "controller.as_printed": True},
                        tmp_path / "serial")
    assert ok["metrics"]["rms_e"] == summary["metrics"]["rms_e"]
    div = recs[(1.0, -5.0)]
    assert div["status"] == "error" and div["failed_instance"] == "controller"
    assert "ran away" in div["message"] and "fmi2DoStep returned discard" in div["message"]
    assert 0 < div["steps_completed"] < 230
    for l5 in (1.0, -5.0):
        err = recs[(-1.0, l5)]
        assert err["status"] == "error" and err["failed_instance"] == "plant"
        assert "fmi2ExitInitializationMode" in err["message"] and err["steps_completed"] == 0
    assert agg["status_counts"] == {"ok": 1, "diverged": 0, "error": 3, "timeout": 0,
                                    "crashed": 0}
    assert {f["status"] for f in agg["failures"]} == {"error"}
    assert "ran away" in (out / "runs.csv").read_text()


def test_timeouts_soft_and_stuck(cluster, sleeper_fmu, write_study, tmp_path):
    scn = tmp_path / "sleeper.toml"
    scn.write_text(f"""
description = "a clock that may sleep inside doStep"
stop_time = 1.0
step = 0.1
[fmus.clock]
path = "{sleeper_fmu}"
[record]
variables = ["clock.y"]
[metrics]
y = "y"
y_d = "y"
u = "y"
""")
    st = write_study("""
        scenario = "{scn}"
        timeout = 1.0
        [grid]
        "clock.nap" = [0.0, 0.4, 30.0]   # 0.4 s per step from t = 0.5: over the limit between
                                         # steps; 30 s: stuck inside one doStep
        """, scn=scn)
    out = tmp_path / "study"
    t0 = time.monotonic()
    agg = run_study(load_study(st), out, scheduler=cluster, progress=False, hard_grace=1.0)
    assert time.monotonic() - t0 < 25
    recs = {r["values"]["clock.nap"]: r for r in read_journal(out / "runs.jsonl")}
    assert recs[0.0]["status"] == "ok" and recs[0.0]["steps_completed"] == 10
    soft = recs[0.4]
    assert soft["status"] == "timeout" and 5 <= soft["steps_completed"] < 10
    assert "no result within 1 s" in soft["message"]
    stuck = recs[30.0]
    assert stuck["status"] == "timeout" and "worker restarted" in stuck["message"]
    assert agg["complete"] and agg["status_counts"]["timeout"] == 2


def _sweep(*args: str) -> list[str]:
    return [sys.executable, "-m", "cosim.cli", "sweep", *args]


def test_killed_study_resumes_without_recomputing(cluster, payload_scenario, write_study,
                                                  tmp_path):
    st = write_study("""
        scenario = "{scn}"
        stop_time = 0.0
        [grid]
        "plant.m_p" = [1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 2.75]
        """, scn=payload_scenario)
    out = tmp_path / "study"
    journal = out / "runs.jsonl"
    proc = subprocess.Popen(_sweep(str(st), "--out", str(out), "--workers", "2", "--quiet"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while len(read_journal(journal)) < 2:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)  # no clean-up code runs
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = read_journal(journal)
    assert 2 <= len(before) < 8
    first_lines = journal.read_text().splitlines()[:len(before)]

    # resumed on the shared cluster (as on a remote one: FMU bytes shipped to its workers)
    res = subprocess.run(_sweep(str(st), "--out", str(out), "--resume", "--scheduler", cluster),
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert f"8 runs, {len(before)} already done, {8 - len(before)} to run" in res.stdout
    after = read_journal(journal)
    assert len(after) == 8 and len({r["run_id"] for r in after}) == 8
    assert journal.read_text().splitlines()[:len(before)] == first_lines  # untouched
    assert {r["values"]["plant.m_p"] for r in after} == {1.0 + 0.25 * i for i in range(8)}
    study = json.loads((out / "study.json").read_text())
    assert study["complete"] and study["finished"] == 8

    again = subprocess.run(_sweep(str(st), "--out", str(out), "--resume", "--quiet"),
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and len(read_journal(journal)) == 8  # nothing left to run

    fresh = subprocess.run(_sweep(str(st), "--out", str(out), "--quiet"),
                           capture_output=True, text=True, timeout=60)
    assert fresh.returncode == 2 and "--resume" in fresh.stderr
    assert len(fresh.stderr.strip().splitlines()) == 1


def test_cli_usage_errors_are_one_line(tmp_path, write_study):
    bad = write_study('scenario = "paper-payload"\n[grid]\n"plant.m_p" = "x"\n')
    for args in ([str(bad), "--out", str(tmp_path / "o")],
                 ["no-such-study", "--out", str(tmp_path / "o")],
                 ["payload-stiffness", "--out", str(tmp_path / "o"), "--workers", "2",
                  "--scheduler", "tcp://127.0.0.1:1"]):
        res = subprocess.run(_sweep(*args), capture_output=True, text=True, timeout=60)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
