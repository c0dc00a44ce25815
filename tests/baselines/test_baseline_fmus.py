"""The baseline FMUs (PidController, ExactModelController) and controller FMUs built for one
configuration (``nfbc build --config``): validation, agreement with the in-process code, told plant
parameters, sizing by the configuration, refusals."""
from __future__ import annotations

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from cosim.cli import main
from fmu_src.core.config_file import load_config
from fmu_src.core.config_file import DEFAULT_CONFIG_FILE, default_config
from fmu_src.core.pid import TUNED, PidController
from fmu_src.core.stack import Controller
from plant_model import flexible_joint as fj

T = 0.01
FMI2_ERROR = 3
DC_CONFIG = DEFAULT_CONFIG_FILE.parent / "dc_motor_arm.toml"
SHORT = {"commissioning_time": 1.0, "settle_time": 0.5}


@pytest.fixture(scope="module")
def dc_controller(tmp_path_factory):
    """``nfbc build --config dc_motor_arm.toml --name ArmController --out DIR``."""
    out = tmp_path_factory.mktemp("dist_config")
    assert main(["build", "--config", str(DC_CONFIG), "--name", "ArmController",
                 "--out", str(out)]) == 0
    return out / "ArmController.fmu"


@pytest.mark.parametrize("name", ["PidController", "ExactModelController"])
def test_baseline_fmus_pass_fmpy_validate(dist, name):
    assert validate_fmu(str(dist / f"{name}.fmu")) == []


def test_config_built_controller_passes_fmpy_validate(dc_controller):
    assert validate_fmu(str(dc_controller)) == []


# ------------------------------------------------------------------------ PID
def test_pid_fmu_in_closed_loop_equals_the_core(dist, instantiate):
    """From the FMU's default start (0 s: regulation to 0 until tracking starts at 10 s), 2 s
    into tracking."""
    inst = instantiate(dist / "PidController.fmu", "pid")
    de = inst.md.defaultExperiment
    cfg = default_config()
    assert float(de.startTime) == 0.0 and float(de.stepSize) == cfg.T
    assert float(de.stopTime) == cfg.commissioning_time + 100.0
    inst.initialize(float(de.startTime))
    core = PidController.from_config(cfg)
    state = core.initial_state()
    x_a, x_b = np.full(4, 0.01), np.full(4, 0.01)
    p = fj.FlexibleJointParams()
    n = cfg.n_commissioning + 200
    got, expected = [], []
    for k in range(n):
        inst.set(y=x_a[0])
        inst.fmu.doStep(float(de.startTime) + k * T, T)
        u = inst.get("u")[0]
        got.append(u)
        x_a = fj.step(x_a, u, T, p)
        expected.append(core.step(state, x_b[0]))
        x_b = fj.step(x_b, expected[-1], T, p)
    np.testing.assert_array_equal(got, expected)
    out = core.outputs(state)
    assert inst.get("y_d", "e", "I", "D") == [out[k] for k in ("y_d", "e", "I", "D")]
    # the master's time of the last sample, and the start of tracking on that clock
    assert inst.get("t", "tracking_start") == [(n - 1) * T, cfg.commissioning_time]
    assert inst.fmu.getInteger([inst.variables["phase"].valueReference]) == [1]
    assert inst.get("Kp", "u_max") == [TUNED["default"].Kp, TUNED["default"].u_max]


def test_pid_fmu_takes_the_reference_and_gains_of_the_chosen_configuration(dist, instantiate):
    inst = instantiate(dist / "PidController.fmu", "pid_dc")
    inst.initialize(-14.0, config="dc_motor_arm.toml")
    cfg = load_config(DC_CONFIG)
    core = PidController.from_config(cfg)
    assert core.gains == TUNED["dc-motor-arm"]
    state = core.initial_state()
    ys = 0.3 * np.sin(0.37 * T * np.arange(cfg.n_commissioning + 300))
    for k, y in enumerate(ys):
        inst.set(y=y)
        inst.fmu.doStep(-14.0 + k * T, T)
        assert inst.get("u")[0] == core.step(state, y), k
    assert inst.get("y_d")[0] == core.outputs(state)["y_d"] != 0.0


def test_pid_fmu_gain_change_mid_run_acts_and_fixed_change_is_discarded(dist, instantiate):
    inst = instantiate(dist / "PidController.fmu", "pid_change")
    inst.initialize(0.0, commissioning_time=0.0)
    cfg = default_config().with_parameters({"commissioning_time": 0.0, "settle_time": 0.0})
    core = PidController.from_config(cfg)
    state = core.initial_state()
    for k in range(100):
        if k == 50:
            inst.set(Kp=7.0)
            core.gains = core.gains.with_(Kp=7.0)
        inst.set(y=0.02)
        inst.fmu.doStep(k * T, T)
        assert inst.get("u")[0] == core.step(state, 0.02), k
    before = inst.get("u", "I")
    inst.set(ref_amplitude=3.0)
    with pytest.raises(FMICallException):
        inst.fmu.doStep(100 * T, T)
    assert "PID parameter ref_amplitude=3.0: is fixed" in inst.messages(FMI2_ERROR)
    assert inst.get("u", "I") == before


def test_pid_fmu_state_round_trips_into_another_instance(dist, instantiate):
    a = instantiate(dist / "PidController.fmu", "a")
    a.initialize(0.0, commissioning_time=0.0, Kp=3.0)
    ys = 0.1 * np.cos(0.5 * T * np.arange(120))
    for k in range(60):
        a.set(y=ys[k])
        a.fmu.doStep(k * T, T)
    blob = a.fmu.serializeFMUstate(a.fmu.getFMUstate())
    after = []
    for k in range(60, 120):
        a.set(y=ys[k])
        a.fmu.doStep(k * T, T)
        after.append(a.get("u")[0])
    b = instantiate(dist / "PidController.fmu", "b")
    b.initialize(0.0)
    b.fmu.setFMUstate(b.fmu.deSerializeFMUstate(blob))
    again = []
    for k in range(60, 120):
        b.set(y=ys[k])
        b.fmu.doStep(k * T, T)
        again.append(b.get("u")[0])
    assert again == after
    assert b.get("Kp") == [3.0]


def test_pid_without_tuned_gains_for_a_configuration_names_what_to_set(dist, instantiate,
                                                                      tmp_path):
    other = tmp_path / "other.toml"
    other.write_text(DC_CONFIG.read_text().replace('name = "dc-motor-arm"', 'name = "other-arm"'))
    inst = instantiate(dist / "PidController.fmu", "pid_other")
    with pytest.raises(FMICallException):
        inst.initialize(0.0, config=str(other))
    assert "PID: no tuned gains for configuration 'other-arm'" in inst.messages(FMI2_ERROR)
    assert "set Kp, Ki, Kd, Tf, Tt" in inst.messages(FMI2_ERROR)
    given = instantiate(dist / "PidController.fmu", "pid_other_given")
    given.initialize(-14.0, config=str(other), Kp=1.0, Ki=0.5, Kd=0.1, Tf=0.02, Tt=1.0)
    given.set(y=0.1)
    given.fmu.doStep(-14.0, T)
    assert given.get("u") == [-0.1]                      # Kp e, nothing else yet (u_max = inf)


# ------------------------------------------------------------------------ exact model
def test_exact_fmu_equals_the_in_process_exact_baseline_and_follows_the_told_payload(
        dist, instantiate):
    from cosim.simulate import Scenario, simulate

    cfg = default_config().with_parameters(SHORT)
    sc = Scenario("told", 1.0, events=((0.5, {"m_p": 4.0}),))
    ref = simulate(sc, cfg, exact=True)
    assert ref["status"] == "ok", ref["message"]
    inst = instantiate(dist / "ExactModelController.fmu", "exact")
    inst.initialize(-1.0, **SHORT)
    p = fj.FlexibleJointParams()
    x = np.full(4, 0.01)
    us, ys = [], []
    for k in range(len(ref["u"])):
        t = -1.0 + k * T
        if t >= 0.5 - 1e-9 and p.m_p != 4.0:
            p = p.with_(m_p=4.0)
            inst.set(m_p=4.0)                       # told, as nfbc compare does
        inst.set(y=x[0])
        inst.fmu.doStep(t, T)
        us.append(inst.get("u")[0])
        ys.append(x[0])
        x = fj.step(x, us[-1], T, p)
    np.testing.assert_array_equal(ys, ref["y"])
    np.testing.assert_array_equal(us, ref["u"])


def test_exact_fmu_refuses_a_fixed_plant_parameter_change_and_a_wrong_order(dist, instantiate):
    inst = instantiate(dist / "ExactModelController.fmu", "exact_fixed")
    inst.initialize(0.0, commissioning_time=0.0, settle_time=0.0)
    inst.set(y=0.01)
    inst.fmu.doStep(0.0, T)
    inst.set(J_m=0.001)
    with pytest.raises(FMICallException):
        inst.fmu.doStep(T, T)
    assert "parameter J_m=0.001: is fixed" in inst.messages(FMI2_ERROR)
    other = instantiate(dist / "ExactModelController.fmu", "exact_order")
    with pytest.raises(FMICallException):
        other.initialize(0.0, plant="dc_motor_arm")
    assert ("parameter plant='dc_motor_arm' has order 3, configuration 'default' has m = 4"
            in other.messages(FMI2_ERROR))
    paper = instantiate(dist / "ExactModelController.fmu", "exact_paper")
    with pytest.raises(FMICallException):
        paper.initialize(0.0, config="paper")
    assert ("configuration 'paper' is not in normal-form coordinates"
            in paper.messages(FMI2_ERROR))


def test_exact_fmu_exposes_the_plant_parameters_as_the_plant_fmus_do(dist, unpacked):
    from cosim.scenarios.controllers import _TOLD_PREFIX, TOLD_PLANTS
    from plant_model.exact_fmu import PLANTS

    _, md = unpacked(dist / "ExactModelController.fmu")
    by_name = {v.name: v for v in md.modelVariables}
    for model, kind in TOLD_PLANTS.items():
        assert PLANTS[kind][3] == _TOLD_PREFIX[kind]
        _, plant_md = unpacked(dist / f"{model}.fmu")
        plant_params = {v.name: v for v in plant_md.modelVariables
                        if v.causality == "parameter" and v.type == "Real" and "[" not in v.name}
        for name, v in plant_params.items():
            mine = by_name[_TOLD_PREFIX[kind] + name]
            assert (mine.variability, mine.unit, float(mine.start)) == \
                (v.variability, v.unit, float(v.start)), name


# ------------------------------------------------------------------ built for one configuration
def test_config_built_controller_is_sized_by_its_configuration(dc_controller, unpacked,
                                                               instantiate):
    _, md = unpacked(dc_controller)
    cfg = load_config(DC_CONFIG)
    assert md.coSimulation.modelIdentifier == "ArmController"
    de = md.defaultExperiment      # from 0: 14 s of commissioning, then 100 s of tracking
    assert (float(de.startTime), float(de.stopTime)) == (0.0, cfg.commissioning_time + 100.0)
    assert cfg.commissioning_time == 14.0
    by_name = {v.name: v for v in md.modelVariables}
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert {"x_hat[1]", "x_hat[2]", "x_hat[3]", "z[3]", "x_d[2]", "x_d[3]", "f_hat[3]",
            "g_hat[3]"} <= outputs
    assert not {"x_hat[4]", "z[4]", "x_d[4]", "f_hat[4]", "g_hat[4]", "f_hat[2]"} & outputs
    assert by_name["config"].start == "builtin/dc_motor_arm.toml"
    params = {v.name for v in md.modelVariables if v.causality == "parameter"} - {"config"}
    assert params == set(cfg.parameters())
    assert by_name["x_hat[3]"].unit == "rad/s2" and by_name["u"].unit is None
    inst = instantiate(dc_controller, "arm")
    inst.initialize(0.0)
    ctrl = Controller(cfg)
    state = ctrl.initial_state()
    for k, y in enumerate(0.01 + 0.001 * np.arange(30)):
        inst.set(y=y)
        inst.fmu.doStep(k * T, T)
        assert inst.get("u")[0] == ctrl.step(state, y), k
    assert inst.get("f_hat[3]", "x_hat[3]") == [ctrl.outputs(state)[n]
                                                for n in ("f_hat[3]", "x_hat[3]")]


@pytest.mark.parametrize("args,needle", [
    (["--config", "/nonexistent/x.toml"], "--config /nonexistent/x.toml: no such file"),
    (["--config", str(DC_CONFIG), "--name", "1bad"], "must be an ASCII identifier"),
    (["--config", str(DC_CONFIG), "--name", "PidController"], "taken by a project FMU"),
    (["--name", "Foo"], "give --config"),
    (["--config", str(DC_CONFIG), "plant"], "do not name FMUs with it"),
])
def test_build_config_refuses_bad_input_with_one_line(args, needle, tmp_path, capsys):
    assert main(["build", *args, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1
    assert not list(tmp_path.iterdir())


def test_build_config_refuses_an_inconsistent_configuration(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(DC_CONFIG.read_text().replace('f = [0.0, 0.0, "alpha"]', 'f = [0.0, "alpha"]'))
    assert main(["build", "--config", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "structure.f=[0.0, 'alpha']: needs 3 entries" in err
    assert not (tmp_path / "out").exists()
