"""A sampled controller in any master: communication steps finer than, equal to or coarser than the
sample period T, variable steps, and the master's clock (fmu_src/fmi/sampling.py, both controller FMUs
under FMPy)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from fmu_src.core.config_file import default_config
from fmu_src.fmi.sampling import SampleClock, StepPlan

T = 0.01
FMI2_WARNING, FMI2_DISCARD, FMI2_ERROR = 1, 2, 3
SHORT = {"commissioning_time": 2.0, "settle_time": 0.5}   # 2 s of commissioning, then tracking
N_SAMPLES = 260                                           # 2 s commissioning + 0.6 s tracking


def _outputs(md):
    return [v.name for v in md.modelVariables if v.causality == "output" and v.type == "Real"]


def _init(inst, parameters, start_time):
    inst.fmu.setupExperiment(startTime=start_time)
    inst.fmu.enterInitializationMode()
    for name, value in parameters.items():
        inst.fmu.setReal([inst.vr[name]], [float(value)])
    inst.fmu.exitInitializationMode()


def _closed_loop(instantiate, unzipped, j, t0=-2.0, n=N_SAMPLES, name=""):
    """Controller and plant FMUs, Gauss-Seidel, communication step T / j; the controller's outputs
    and the plant's y at each sample instant (after the controller's doStep there)."""
    ctrl = instantiate("controller", name=f"c{j}{name}")
    plant = instantiate("plant", name=f"p{j}{name}")
    _init(ctrl, SHORT, t0)
    _init(plant, {}, t0)
    names = _outputs(unzipped["controller"][1])
    h = T / j
    rows = []
    for i in range(n * j):
        t = t0 + i * h
        y = plant.get("y")[0]
        ctrl.set(y=y)
        ctrl.fmu.doStep(t, h)
        if i % j == 0:
            rows.append([y, *ctrl.get(*names)])
        plant.set(u=ctrl.get("u")[0])
        plant.fmu.doStep(t, h)
    return np.array(rows), names


_REFERENCE: dict = {}


@pytest.fixture
def reference_run(instantiate, unzipped):
    """The h = T closed loop (computed once per session)."""
    if "run" not in _REFERENCE:
        _REFERENCE["run"] = _closed_loop(instantiate, unzipped, 1, name="ref")
    return _REFERENCE["run"]


# ------------------------------------------------------------------------------ the clock alone
def test_sample_clock_plans():
    c = SampleClock(T, -10.0)
    start = (0, 0.0)
    assert c.plan(T, 0, start) == (StepPlan(0, True, 0), (1, 0.0))        # h = T: every step
    plan, half = c.plan(T / 2, 0, start)                                   # h = T/2: sample ...
    assert plan == StepPlan(0, True, 0) and half == (0, 0.5)
    assert c.plan(T / 2, 1, half) == (StepPlan(0, False, 0), (1, 0.0))    # ... then hold
    plan, pos = c.plan(0.003, 0, start)                                    # variable steps
    assert c.plan(0.007, 1, pos) == (StepPlan(0, False, 0), (1, 0.0))
    assert c.plan(16 * T, 0, start) == (StepPlan(0, True, 16), (16, 0.0))  # n T: open loop
    assert c.plan(16 * T, 1, (16, 0.0)) == (StepPlan(15, True, 16), (32, 0.0))  # bridging 15
    with pytest.raises(ValueError, match=r"h=0.015 .* T=0.01 .*h <= 0.01"):
        c.plan(1.5 * T, 0, start)
    # a master that sums h = T/10 for an hour (360,000 steps; t drifts from t0 + j T by 1e-9 s)
    # still takes exactly one sample per period: positions are carried within a period only
    pos, k, t = start, 0, -10.0
    for _ in range(360_000):
        plan, pos = c.plan(T / 10, k, pos)
        k += plan.take
        t += T / 10
    assert k == 36_000 and pos == (36_000, 0.0) and abs(t - c.instant(36_000)) > 1e-10


# ------------------------------------------------------------------------------ finer steps
@pytest.mark.parametrize("j", [2, 5, 10])
def test_finer_steps_give_the_h_equal_T_samples_bit_for_bit(instantiate, unzipped, reference_run, j):
    """Closed loop (controller and plant FMUs) at h = T/j: every controller output and the plant's
    y at every sample instant equal the h = T run's, bit for bit (commissioning and tracking)."""
    ref, names = reference_run
    got, _ = _closed_loop(instantiate, unzipped, j)
    assert got.shape == ref.shape
    for col, name in enumerate(["y", *names]):
        np.testing.assert_array_equal(got[:, col], ref[:, col], err_msg=name)


def test_random_variable_steps_give_the_same_samples(instantiate, unzipped, reference_run):
    """Seeded random steps summing to T within each sample period (and y between the instants
    set to junk that must be ignored): the controller's outputs after each sample instant equal
    the h = T run's, bit for bit."""
    ref, names = reference_run
    rng = np.random.default_rng(14)
    ctrl = instantiate("controller", name="variable")
    t0 = -2.0
    _init(ctrl, SHORT, t0)
    got = []
    for k in range(N_SAMPLES):
        cuts = np.sort(rng.uniform(0.0, T, size=rng.integers(0, 6)))
        points = [t0 + k * T] + [t0 + k * T + c for c in cuts] + [t0 + (k + 1) * T]
        for i, (a, b) in enumerate(zip(points[:-1], points[1:])):
            ctrl.set(y=ref[k, 0] if i == 0 else 100.0 + rng.standard_normal())
            ctrl.fmu.doStep(a, b - a)
            if i == 0:
                got.append(ctrl.get(*names))
    np.testing.assert_array_equal(np.array(got), ref[:, 1:])


def test_a_step_passing_a_sample_instant_and_ending_between_two_is_refused(instantiate):
    """1.5 T from a sample instant: fmi2Discard, a message naming T, h and what would work, the
    state kept (the run goes on with a step that works)."""
    inst = instantiate("controller", name="refuse")
    _init(inst, SHORT, 0.0)
    inst.set(y=0.01)
    inst.fmu.doStep(0.0, T)
    u = inst.get("u")
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(T, 1.5 * T)
    assert info.value.status == FMI2_DISCARD
    text = inst.messages(FMI2_ERROR)
    assert "h=0.015" in text and "T=0.01" in text and "h <= 0.01" in text and "T/n" in text
    assert inst.get("u") == u
    inst.fmu.doStep(T, T)
    assert math.isfinite(inst.get("u")[0])


# ------------------------------------------------------------------------------ coarser steps
@pytest.mark.parametrize("which", ["controller", "pid"])
def test_steps_of_n_T_run_open_loop_with_one_warning(instantiate, which, n=4):
    """h = 4 T: every step succeeds, y is taken at the communication points (interpolated between),
    u is held; one warning, at fmi2Warning status, says closed-loop control needs h <= T."""
    inst = instantiate(which, name=f"{which}_coarse")
    _init(inst, SHORT if which == "controller" else {"commissioning_time": 2.0}, 0.0)
    for i in range(150):                    # 6 s: commissioning, then tracking
        inst.set(y=0.1 * math.sin(0.5 * i * n * T))
        inst.fmu.doStep(i * n * T, n * T)
        u, t = inst.get("u", "t")
        assert math.isfinite(u) and t == pytest.approx(i * n * T, abs=1e-9)
    warnings = [m for status, _, m in inst.logs if status == FMI2_WARNING]
    assert len(warnings) == 1, warnings
    assert "h=0.04" in warnings[0] and "T=0.01" in warnings[0] and "h <= T" in warnings[0]
    assert inst.fmu.getInteger([inst.vr["phase"]]) == [1]


# ------------------------------------------------------------------------------ the master's clock
def test_a_run_started_at_0_tracks_from_the_commissioning_length(instantiate, unzipped):
    """Started by the master at t = 0 with the default commissioning (10 s): phase 1 and y_d != 0
    from t = 10 s, tracking_start = 10, t the master's time; the DefaultExperiment is consistent
    with it (from 0, 100 s of tracking after tracking_start)."""
    cfg = default_config()
    md = unzipped["controller"][1]
    de = md.defaultExperiment
    assert float(de.startTime) == 0.0
    assert float(de.stopTime) == cfg.commissioning_time + 100.0
    ctrl = instantiate("controller", name="from0")
    plant = instantiate("plant", name="plant0")
    _init(ctrl, {}, 0.0)
    _init(plant, {}, 0.0)
    assert ctrl.get("tracking_start") == [cfg.commissioning_time]
    phase, yd, ts = [], [], []
    for k in range(cfg.n_commissioning + 300):
        t = k * T
        ctrl.set(y=plant.get("y")[0])
        ctrl.fmu.doStep(t, T)
        phase.append(ctrl.fmu.getInteger([ctrl.vr["phase"]])[0])
        yd_k, t_k = ctrl.get("y_d", "t")
        yd.append(yd_k)
        ts.append(t_k)
        plant.set(u=ctrl.get("u")[0])
        plant.fmu.doStep(t, T)
    ts, phase, yd = np.array(ts), np.array(phase), np.array(yd)
    np.testing.assert_allclose(ts, T * np.arange(len(ts)), rtol=0, atol=1e-9)
    assert np.all(phase[ts < 10.0 - 1e-9] == 0) and np.all(phase[ts > 10.0 - 1e-9] == 1)
    assert np.all(yd[ts < 10.0 - 1e-9] == 0.0) and np.all(yd[ts > 10.0 + 1e-9] > 0.0)
    assert abs(plant.get("y")[0] - yd[-1]) < 0.05                # and it tracks


@pytest.mark.parametrize("model", ["NeuroFuzzyController", "PidController"])
def test_fmpy_simulate_with_no_options_runs_to_the_stop_time(controller_fmu, pid_fmu, tmp_path,
                                                             fmpy_cmd, run, model):
    """`fmpy simulate X.fmu` (FMPy coarsens the 0.01 s step to 0.16 s for a 110 s run): exit 0 and
    a row at every communication point up to the stop time, finite u."""
    out = tmp_path / "out.csv"
    fmu = controller_fmu if model == "NeuroFuzzyController" else pid_fmu
    result = run([*fmpy_cmd, "simulate", str(fmu), "--output-file", str(out)])
    assert result.returncode == 0, result.stdout + result.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True)
    assert rows["time"][0] == 0.0 and rows["time"][-1] == pytest.approx(110.0)
    # 0, 0.16, ..., 109.92 (688 points), then the last step of 0.08 s to 110
    assert len(rows) == 689
    np.testing.assert_allclose(np.diff(rows["time"]), [0.16] * 687 + [0.08], rtol=0, atol=1e-9)
    assert np.all(np.isfinite(rows["u"])) and np.all(rows["tracking_start"] == 10.0)
    assert rows["phase"][-1] == 1


# ------------------------------------------------------------------------------ the sample period
def test_a_sample_period_of_5_ms_equals_the_in_process_simulation(instantiate):
    """Parameter T = 0.005 s, stepped at h = 0.005 s with the plant FMU (which integrates 10
    sub-steps, as the in-process simulator does): u and y equal cosim.simulate's bit for bit,
    through commissioning into tracking."""
    from cosim.simulate import simulate

    values = {**SHORT, "T": 0.005}
    ref = simulate("b", default_config().with_parameters(values), stop_time=1.0)
    assert ref["status"] == "ok"
    ctrl, plant = instantiate("controller", name="c5ms"), instantiate("plant", name="p5ms")
    _init(ctrl, values, -2.0)
    _init(plant, {}, -2.0)
    us, ys = [], []
    for k in range(len(ref["u"])):
        t = -2.0 + k * 0.005
        y = plant.get("y")[0]
        ctrl.set(y=y)
        ctrl.fmu.doStep(t, 0.005)
        us.append(ctrl.get("u")[0])
        ys.append(y)
        plant.set(u=us[-1])
        plant.fmu.doStep(t, 0.005)
    np.testing.assert_array_equal(us, ref["u"])
    np.testing.assert_array_equal(ys, ref["y"])


def test_a_sample_period_that_cannot_work_is_refused_at_initialization(instantiate):
    inst = instantiate("controller", name="T20ms")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.setReal([inst.vr["T"]], [0.02])
    with pytest.raises(FMICallException):
        inst.fmu.exitInitializationMode()
    text = inst.messages(FMI2_ERROR)
    assert "T=0.02" in text and "eta=0.01" in text, text
