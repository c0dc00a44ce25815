"""Faults the controller must survive: each shipped scenario in cosim/scenarios/faults/ through the
FMPy master from freshly built FMUs; figures recomputed from result.csv (docs/reliability.md)."""
import numpy as np
import pytest

from cosim.engine import metrics
from cosim.engine.run import run
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import ScenarioError, load_scenario

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def project_root(project_dist):
    return project_dist("plant", "controller", packages=True, name="faults_project")


def _run(project_root, tmp_path, name):
    outcome, _ = run(bind(load_scenario(f"faults/{name}", root=project_root)), tmp_path)
    r = read_result(tmp_path)
    t = r["time"]
    tr = t >= 0
    return outcome, r, t[tr], (r["y"] - r["y_d"])[tr], r["u"][tr]


@pytest.mark.parametrize("name,rms_max,u_max,du_max", [
    # the noise measured while commissioning sets the smoothing (du_noise = 0.4 N.m,
    # fmu_src/core/noise.py): RMS du 1.95 -> 0.36 N.m at 1e-4 rad for RMS e 0.0046 -> 0.0062, and
    # 19 -> about 5 N.m at 1e-3 rad for RMS e 0.0056 -> 0.0104 (docs/design.md, the trade-off)
    ("noise-1e-4", 0.0075, 15.0, 0.5),
    ("quantization-4096", 0.006, 30.0, 2.0),
    ("noise-1e-3", 0.013, 60.0, 8.0),
])
def test_measurement_noise_and_quantisation(project_root, tmp_path, name, rms_max, u_max,
                                            du_max):
    outcome, r, t, e, u = _run(project_root, tmp_path, name)
    assert outcome.status == "ok", outcome.message
    assert not np.array_equal(r["y_meas"], r["y"])       # the fault really was applied
    assert metrics.rms(e) <= rms_max and metrics.max_abs(u) <= u_max
    assert metrics.chatter(u) <= du_max
    for rec in metrics.recovery_times(t, e, [15.0, 25.0]):
        assert rec is not None and rec <= 1.0


def test_dropped_samples_are_bridged_flagged_and_recovered(project_root, tmp_path):
    outcome, r, t, e, u = _run(project_root, tmp_path, "dropouts")
    assert outcome.status == "ok", outcome.message
    missing = np.isnan(r["y_meas"])
    assert int(missing.sum()) == 1 + 1 + 10 + 10 + 1
    assert np.array_equal(r["sensor_ok"] == 0.0, missing)  # flagged exactly when missing
    assert np.all(np.isfinite(r["u"]))
    assert metrics.rms(e) <= 0.006                          # nominal 0.0046
    assert metrics.max_abs(e[(t >= 18.2) & (t < 19.0)]) < 0.05   # recovered after the burst


def test_stuck_sensor_is_detected_flagged_and_survived(project_root, tmp_path):
    outcome, r, t, e, u = _run(project_root, tmp_path, "stuck-sensor")
    assert outcome.status == "ok", outcome.message
    flagged = r["time"][r["sensor_ok"] == 0.0]
    assert flagged.size >= 40                               # 0.5 s freeze, flagged after 0.05 s
    assert 10.2 <= flagged.min() <= 10.3 and flagged.max() < 10.75
    after = t >= 12.0
    assert metrics.rms(e[after]) <= 0.006                   # tracks again after the fault
    # the samples taken before the flag are undone and re-acquisition shifts the estimate onto
    # the measurement: no spike (2700 N.m when the jump went through the high-gain injection)
    assert metrics.max_abs(u) <= 20.0


def test_actuator_saturation_with_anti_windup(project_root, tmp_path):
    outcome, r, t, e, u = _run(project_root, tmp_path, "saturation")
    assert outcome.status == "ok", outcome.message
    assert metrics.max_abs(u) <= 6.0 + 1e-12
    assert metrics.rms(e) <= 0.008


@pytest.mark.parametrize("name,rms_max", [("payload-5-0.5", 0.008), ("spring-step", 0.004)])
def test_plant_changes_beyond_the_paper(project_root, tmp_path, name, rms_max):
    outcome, r, t, e, u = _run(project_root, tmp_path, name)
    assert outcome.status == "ok", outcome.message
    assert metrics.rms(e) <= rms_max
    for rec in metrics.recovery_times(t, e, [15.0, 25.0]):
        assert rec is not None and rec <= 1.0


def test_finer_master_steps_track_with_the_samples_of_the_sample_period(project_root, tmp_path):
    """h = 0.005 s = T/2 (`step-0.005`): the controller samples at its instants and holds u
    between; the rows there equal paper-payload's (h = T) bit for bit, and so do the summary's
    metrics (taken at the sample instants)."""
    from cosim.engine.run import run as run_dir

    ref_dir, fine_dir = tmp_path / "ref", tmp_path / "fine"
    _, ref = run_dir(bind(load_scenario("paper-payload", root=project_root)), ref_dir)
    outcome, fine = run_dir(bind(load_scenario("faults/step-0.005", root=project_root)), fine_dir)
    assert outcome.status == "ok", outcome.message
    a, b = read_result(ref_dir), read_result(fine_dir)
    assert len(b) == 2 * len(a)
    for name in a.dtype.names:
        np.testing.assert_array_equal(b[name][::2], a[name], err_msg=name)
    assert fine["metrics"] == ref["metrics"]
    assert fine["metrics"]["rms_e"] <= 0.005


def test_a_master_step_not_dividing_the_sample_period_is_refused_in_a_loop(project_root):
    """h = 0.004 s: the FMU would refuse the step passing t = 0.01 s; nfbc says so at once."""
    from cosim.scenarios.schema import with_overrides

    sc = with_overrides(load_scenario("paper-payload", root=project_root), step=0.004)
    with pytest.raises(ScenarioError, match=r"h=0.004 s does not divide the sample period T=0.01"):
        bind(sc)


@pytest.mark.parametrize("h", ["0.02", "0.05"])
def test_a_master_step_longer_than_the_sample_period_is_refused_in_a_loop(project_root, h):
    """h = 2 T, 5 T with the controller in the loop: refused before anything runs, with the reason
    (closed-loop control needs h <= T; open loop at n T the loop diverges, docs/reliability.md)."""
    with pytest.raises(ScenarioError) as info:
        bind(load_scenario(f"faults/step-{h}", root=project_root))
    text = str(info.value)
    assert f"h={h}" in text and "T=0.01" in text and "closed-loop control needs h <= T" in text


def test_fmpy_simulate_without_output_interval_runs_open_loop_with_one_warning(project_root,
                                                                               tmp_path):
    """FMPy coarsens the step when --output-interval is unset (0.01 -> 0.16 s for the default 110 s
    run): the controller runs to the stop time open loop and says so once, at warning level
    (shown here with --debug-logging: pythonfmu 0.7.0's binary passes messages only then)."""
    import subprocess
    import sys

    fmu = project_root / "dist" / "NeuroFuzzyController.fmu"
    out = tmp_path / "out.csv"
    proc = subprocess.run([sys.executable, "-c", "from fmpy.cli import main; main()", "simulate",
                           str(fmu), "--debug-logging", "--output-file", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    text = proc.stdout + proc.stderr
    assert text.count("[WARNING]") == 1 and "Closed-loop control needs h <= T" in text, text
    assert "h=0.16 is 16 sample periods" in text and "[ERROR]" not in text
    times = [float(r.split(",")[0]) for r in out.read_text().splitlines()[1:]]
    assert times[0] == 0.0 and times[-1] == pytest.approx(110.0) and len(times) == 689
