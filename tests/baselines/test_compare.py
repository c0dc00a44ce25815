"""``nfbc compare``: one scenario, several controller FMUs; the scenario's adaptation to each, the
tables recomputed from result.csv, the PID run against the in-process PID loop, CLI refusals."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from cosim.engine import metrics
from cosim.cli import main
from cosim.compare import compare
from cosim.pid_tuning import simulate_pid
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.controllers import CONTROLLERS, for_controller
from cosim.scenarios.schema import load_scenario, parse_scenario, with_overrides


@pytest.fixture(scope="module")
def short_comparison(baseline_root, tmp_path_factory):
    """paper-payload to t = 0.5 s (from -10 s) with the three controllers."""
    sc = with_overrides(load_scenario("paper-payload", root=baseline_root), stop_time=0.5)
    out = tmp_path_factory.mktemp("cmp")
    return compare(sc, ["nfbc", "pid", "exact"], out, root=baseline_root), out


def test_every_controller_runs_and_the_files_are_written(short_comparison):
    result, out = short_comparison
    assert [r["controller"] for r in result["rows"]] == ["nfbc", "pid", "exact"]
    assert all(r["status"] == "ok" for r in result["rows"]), result["rows"]
    for name in ("nfbc", "pid", "exact"):
        assert (out / name / "result.csv").is_file() and (out / name / "summary.json").is_file()
    for f in ("comparison.csv", "comparison.md", "comparison.png", "comparison.json"):
        assert (out / f).stat().st_size > 0, f
    md = (out / "comparison.md").read_text()
    assert "| nfbc | ok |" in md and "| pid | ok |" in md and "| exact | ok |" in md
    assert "told: event at t = 15 s sets controller.m_p = 4.0 (as plant.m_p)" in md


def test_table_equals_metrics_recomputed_from_each_result(short_comparison):
    result, out = short_comparison
    with open(out / "comparison.csv", newline="") as f:
        table = {row["controller"]: row for row in csv.DictReader(f)}
    y_d = None
    for name in ("nfbc", "pid", "exact"):
        d = read_result(out / name / "result.csv")
        assert len(d) == 1050                                   # -10 s .. 0.5 s
        tr = d["time"] >= -1e-9
        e, u = (d["y"] - d["y_d"])[tr], d["u"][tr]
        assert float(table[name]["rms_e"]) == pytest.approx(metrics.rms(e), rel=1e-12)
        assert float(table[name]["max_abs_e"]) == pytest.approx(metrics.max_abs(e), rel=1e-12)
        assert float(table[name]["max_abs_u"]) == pytest.approx(metrics.max_abs(u), rel=1e-12)
        assert float(table[name]["chatter_rms_du"]) == pytest.approx(metrics.chatter(u), rel=1e-12)
        if y_d is None:
            y_d = d["y_d"]
        np.testing.assert_array_equal(d["y_d"], y_d, err_msg=name)  # one reference for all


def test_pid_run_equals_the_in_process_pid_loop(short_comparison):
    _, out = short_comparison
    d = read_result(out / "pid" / "result.csv")
    ref = simulate_pid("a", stop_time=0.5)
    n = len(d)
    np.testing.assert_allclose(d["time"], ref["t"][:n], rtol=0, atol=1e-9)
    assert np.max(np.abs(d["y"] - ref["y"][:n])) <= 1e-9
    assert np.max(np.abs(d["u"] - ref["u"][:n])) <= 1e-9


def test_scenario_is_adapted_to_each_controller(baseline_root):
    sc = parse_scenario({
        "stop_time": 1.0, "start_time": -10.0,
        "start": {"plant": {"m_p": 2.0, "k": 7.0}, "controller": {"c[1]": 12.0, "u_max": 14.0}},
        "events": [{"time": 0.5, "set": {"plant.m_p": 3.0}},
                   {"time": 0.6, "set": {"controller.c[1]": 15.0}}],
        "record": {"variables": ["plant.y", "controller.y_d", "controller.u", "controller.z[1]"]},
    }, root=baseline_root)
    same, notes = for_controller(sc, CONTROLLERS["nfbc"], baseline_root)
    assert same is sc and notes == []
    pid, notes = for_controller(sc, CONTROLLERS["pid"], baseline_root)
    assert dict(pid.start) == {("plant", "m_p"): 2.0, ("plant", "k"): 7.0,
                               ("controller", "u_max"): 14.0}
    assert [e.target for e in pid.events] == [("plant", "m_p")]
    assert pid.record.variables == (("plant", "y"), ("controller", "y_d"), ("controller", "u"))
    assert any("controller.c[1] = 12.0 dropped" in n for n in notes)
    assert any("controller.z[1]" in n and "not recorded" in n for n in notes)
    exact, notes = for_controller(sc, CONTROLLERS["exact"], baseline_root)
    start = dict(exact.start)
    assert start[("controller", "plant")] == "flexible_joint"
    assert start[("controller", "m_p")] == 2.0 and start[("controller", "k")] == 7.0
    assert start[("controller", "c[1]")] == 12.0          # the exact baseline has it
    assert [(e.target, e.value) for e in exact.events] == [
        (("plant", "m_p"), 3.0), (("controller", "m_p"), 3.0), (("controller", "c[1]"), 15.0)]
    bind(exact)                                            # binds to the real FMUs
    bind(pid)


def test_dc_motor_arm_scenario_is_told_to_the_exact_baseline(baseline_root):
    sc = load_scenario("dc-motor-arm", root=baseline_root)
    exact, notes = for_controller(sc, CONTROLLERS["exact"], baseline_root)
    start = dict(exact.start)
    assert start[("controller", "plant")] == "dc_motor_arm"
    assert start[("controller", "config")] == "dc_motor_arm.toml"
    assert start[("controller", "dc.m")] == 0.05
    assert [(e.time, e.target, e.value) for e in exact.events if e.target[0] == "controller"] \
        == [(15.0, ("controller", "dc.m"), 0.1), (25.0, ("controller", "dc.m"), 0.05)]
    pid, _ = for_controller(sc, CONTROLLERS["pid"], baseline_root)
    assert dict(pid.start)[("controller", "config")] == "dc_motor_arm.toml"
    bind(exact)
    bind(pid)


@pytest.mark.parametrize("args,needle", [
    (["paper-payload", "--controllers", "nfbc,lqr"], "unknown controller 'lqr' (known: nfbc, pid, "
                                                     "exact)"),
    (["paper-payload", "--controllers", ","], "--controllers is empty"),
    (["no-such-scenario"], "unknown scenario 'no-such-scenario'"),
    (["paper-payload", "--stop-time", "0.005"], "is not a whole number of steps"),
])
def test_cli_refuses_bad_input_with_one_line_and_status_2(args, needle, tmp_path, capsys):
    assert main(["compare", *args, "--out", str(tmp_path / "cmp")]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert not (tmp_path / "cmp").exists()


def test_a_failed_run_is_reported_with_the_reason_the_fmu_logged(baseline_root, tmp_path):
    """paper-as-printed: the exact model is in normal-form coordinates, the paper's configuration
    is not; the row says so (pythonfmu's own fatal message does not)."""
    sc = with_overrides(load_scenario("paper-as-printed", root=baseline_root), stop_time=0.1)
    result = compare(sc, ["exact", "pid"], tmp_path / "cmp", root=baseline_root, figures=False)
    exact, pid = result["rows"]
    assert exact["status"] == "error" and pid["status"] == "ok"
    assert "configuration 'paper' is not in normal-form coordinates" in exact["message"]
    assert exact["rms_e"] is None
    assert "| exact | error | n/a |" in (tmp_path / "cmp" / "comparison.md").read_text()
