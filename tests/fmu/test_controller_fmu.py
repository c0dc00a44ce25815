"""The NeuroFuzzyController FMU: model description, agreement with the in-process core (alone and in
closed loop with the plant FMU), parameters, FMU state, reset and error handling."""
from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from fmu_src.core.configs import paper_config
from fmu_src.core.config_file import default_config
from fmu_src.core.stack import Controller
from plant_model import flexible_joint as fj

T = 0.01
FMI2_DISCARD, FMI2_ERROR = 2, 3
QUICK = {"commissioning_time": 0.0, "settle_time": 0.0}  # track from the first sample
SHORT = {"commissioning_time": 2.0, "settle_time": 0.5}  # a short commissioning phase first
PLANT = fj.FlexibleJointParams()
X0 = (0.01, 0.01, 0.01, 0.01)


class Loop:
    """The pure plant model in closed loop with a controller (the FMU or the in-process core):
    y_k = x1(t_k) -> controller -> u_k held over [t_k, t_k + T]."""

    def __init__(self, x0=X0, p=PLANT, k=0):
        self.x, self.p, self.k = np.array(x0, dtype=float), p, k

    def run(self, controller_step, n, y_refs=None):
        us = []
        for j in range(n):
            u = controller_step(self.x[0], self.k, None if y_refs is None else y_refs[j])
            us.append(u)
            self.x = fj.step(self.x, u, T, self.p)
            self.k += 1
        return np.array(us)


def fmu_step(inst):
    def step(y, k, y_ref):
        inst.set(y=y)
        if y_ref is not None:
            inst.set(y_ref=y_ref)
        inst.fmu.doStep(k * T, T)
        return inst.get("u")[0]
    return step


def core_step(ctrl, state):
    return lambda y, k, y_ref: ctrl.step(state, y, y_ref)


def run_both(inst, ctrl, state, n, x0=X0, y_refs=None):
    """Closed loops of the FMU and of the core from the same plant state; their u sequences."""
    a, b = Loop(x0), Loop(x0)
    return a.run(fmu_step(inst), n, y_refs), b.run(core_step(ctrl, state), n, y_refs)


def set_parameters(inst, values):
    for name, value in values.items():
        vr = [inst.vr[name]]
        if isinstance(value, bool):
            inst.fmu.setBoolean(vr, [value])
        elif isinstance(value, int):
            inst.fmu.setInteger(vr, [value])
        elif isinstance(value, str):
            inst.fmu.setString(vr, [value])
        else:
            inst.fmu.setReal(vr, [float(value)])


def init(inst, parameters=None, start_time=0.0):
    inst.fmu.setupExperiment(startTime=start_time)
    inst.fmu.enterInitializationMode()
    set_parameters(inst, parameters or {})
    inst.fmu.exitInitializationMode()


# ------------------------------------------------------------------------ model description
def test_fmpy_validate_reports_nothing(controller_fmu):
    assert validate_fmu(str(controller_fmu)) == []


def test_fmutool_check_reports_no_error(controller_fmu, fmutool_cmd, run):
    result = run([*fmutool_cmd, "-input", str(controller_fmu), "-check"])
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "compliant with FMI-2.0" in output and "No semantic error" in output, output


def test_model_description_exposes_every_design_parameter(controller_fmu, unzipped):
    _, md = unzipped["controller"]
    cs = md.coSimulation
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
    assert cs.canHandleVariableCommunicationStepSize      # any steps reaching the sample instants
    de = md.defaultExperiment
    cfg = default_config()
    # from 0: commissioning, then 100 s of tracking from tracking_start = 0 + commissioning_time
    assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == \
        (0.0, cfg.commissioning_time + 100.0, cfg.T)
    by_name = {v.name: v for v in md.modelVariables}
    types = {bool: "Boolean", int: "Integer", str: "String", float: "Real"}
    for name, value in cfg.parameters().items():
        v = by_name[name]
        assert v.causality == "parameter" and v.type == types[type(value)], name
        assert v.variability == ("tunable" if name in cfg.tunable else "fixed"), name
        start = {"Real": float, "Integer": int, "String": str}.get(v.type)
        if start is not None:
            assert start(v.start) == value, name
        assert v.description
    assert by_name["config"].type == "String" and by_name["config"].start == "default"
    for name in ("u", "y_d", "x_hat[1]", "x_hat[4]", "x_d[2]", "x_d[4]", "z[1]", "z[4]",
                 "f_hat[4]", "g_hat[4]", "f_hat[2]", "g_hat[2]"):
        assert by_name[name].causality == "output", name
    assert by_name["u"].unit == "N.m" and by_name["y"].unit == "rad"
    assert by_name["y"].causality == by_name["y_ref"].causality == "input"
    assert all(u.dependencies == [] for u in md.outputs)  # u is computed in doStep only
    assert by_name["tracking_start"].causality == "output" and by_name["tracking_start"].unit == "s"
    assert "master's time" in by_name["t"].description


# ------------------------------------------------------------------------ agreement with the core
def test_fmu_equals_the_core_sample_by_sample(instantiate):
    inst = instantiate("controller")
    init(inst, SHORT)
    cfg = default_config().with_parameters(SHORT)
    ctrl = Controller(cfg)
    state = ctrl.initial_state()
    got, expected = run_both(inst, ctrl, state, cfg.n_commissioning + 150)
    np.testing.assert_array_equal(got, expected)
    names = [n for n in ctrl.outputs(state) if n != "phase"]
    core = ctrl.outputs(state)
    # t: the master's time (started at 0) of the last sample, k - 1 = n_commissioning + 149
    core["t"] = (cfg.n_commissioning + 149) * T
    assert inst.get(*names) == [core[n] for n in names]
    assert inst.get("tracking_start") == [cfg.commissioning_time]
    assert inst.fmu.getInteger([inst.vr["phase"]]) == [1]


def test_closed_loop_with_the_plant_fmu_equals_the_in_process_simulation(instantiate):
    from cosim.simulate import simulate

    reference = simulate("b", stop_time=1.0)
    assert reference["status"] == "ok"
    plant = instantiate("plant", name="plant")
    controller = instantiate("controller", name="controller")
    t0 = -default_config().commissioning_time
    for inst in (plant, controller):
        inst.fmu.setupExperiment(startTime=t0)
        inst.fmu.enterInitializationMode()
    for inst in (plant, controller):
        inst.fmu.exitInitializationMode()
    us, ys = [], []
    for k in range(len(reference["u"])):
        t = t0 + k * T
        y = plant.get("y")[0]
        controller.set(y=y)
        controller.fmu.doStep(t, T)
        u = controller.get("u")[0]
        plant.set(u=u)
        plant.fmu.doStep(t, T)
        us.append(u)
        ys.append(y)
    np.testing.assert_array_equal(us, reference["u"])
    np.testing.assert_array_equal(ys, reference["y"])
    assert controller.get("t")[0] == pytest.approx(reference["t"][-1], abs=1e-12)
    # Both FMUs bundle a package named fmu_src; the host's own stays what it was.
    import fmu_src.core.stack as host_stack
    assert sys.modules["fmu_src.core.stack"] is host_stack


def test_start_values_apply_on_top_of_the_base_configuration(instantiate):
    values = {**QUICK, "c[1]": 12.0, "eta": 0.02, "ref_amplitude": 5.0, "observer_substeps": 3,
              "rls_normalize": False}
    inst = instantiate("controller")
    init(inst, values)
    ctrl = Controller(default_config().with_parameters(values))
    got, expected = run_both(inst, ctrl, ctrl.initial_state(), 150)
    np.testing.assert_array_equal(got, expected)
    assert inst.get("c[1]", "eta") == [12.0, 0.02]


def test_paper_configuration_can_be_chosen(instantiate):
    inst = instantiate("controller")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.setString([inst.vr["config"]], ["paper"])
    inst.fmu.exitInitializationMode()
    ctrl = Controller(paper_config())
    state = ctrl.initial_state()
    try:  # as printed it divides by g_hat = 0 at once (docs/paper-reproduction.md)
        expected = [ctrl.step(state, 0.01)]
    except Exception as exc:
        expected = exc
    inst.set(y=0.01)
    if isinstance(expected, Exception):
        with pytest.raises(FMICallException):
            inst.fmu.doStep(0.0, T)
        assert str(expected) in inst.messages(FMI2_ERROR)
    else:
        inst.fmu.doStep(0.0, T)
        assert inst.get("u") == expected
    assert inst.get("sigma_hat") == [0.0]   # the paper's observer has no extended state
    assert math.isfinite(inst.get("f_hat[2]")[0])                       # identified
    assert inst.get("f_hat[3]", "g_hat[3]") == [0.0, 1.0]               # known: x3' = x4


def test_every_output_is_finite_and_known_functions_give_their_values(instantiate, unzipped):
    """The default configuration identifies f_4, g_4 only; f_2, g_2, f_3, g_3 (outputs because
    other configurations identify them) are known: x2' = x3, x3' = x4."""
    inst = instantiate("controller")
    outputs = [v.name for v in unzipped["controller"][1].modelVariables
               if v.causality == "output" and v.type == "Real"]
    inst.fmu.setupExperiment(startTime=-10.0)
    inst.fmu.enterInitializationMode()
    assert all(math.isfinite(v) for v in inst.get(*outputs))      # initialization mode
    inst.fmu.exitInitializationMode()
    x = np.full(4, 0.01)
    for k in range(1100):                                          # commissioning, then tracking
        inst.set(y=x[0])
        inst.fmu.doStep(-10.0 + k * T, T)
        values = inst.get(*outputs)
        assert all(math.isfinite(v) for v in values), dict(zip(outputs, values))
        x = fj.step(x, inst.get("u")[0], T, fj.FlexibleJointParams(), 20)
    assert inst.get("f_hat[2]", "g_hat[2]", "f_hat[3]", "g_hat[3]") == [0.0, 1.0, 0.0, 1.0]


def test_a_bundled_toml_configuration_can_be_chosen(instantiate):
    from fmu_src.core.config_file import load_config
    from fmu_src.controller_fmu import CONFIG_DIR

    inst = instantiate("controller")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.setString([inst.vr["config"]], ["dc_motor_arm.toml"])
    inst.fmu.exitInitializationMode()
    ctrl = Controller(load_config(CONFIG_DIR / "dc_motor_arm.toml"))
    assert ctrl.m == 3
    state = ctrl.initial_state()
    ys = 0.01 + 0.001 * np.arange(30)
    expected = [ctrl.step(state, y) for y in ys]
    got = []
    for k, y in enumerate(ys):
        inst.set(y=y)
        inst.fmu.doStep(k * T, T)
        got.append(inst.get("u")[0])
    np.testing.assert_array_equal(got, expected)
    assert inst.get("x_hat[4]") == [0.0]  # m = 3: no fourth state
    assert inst.get("f_hat[3]")[0] == ctrl.outputs(state)["f_hat[3]"]


def test_external_reference_input(instantiate):
    values = {**QUICK, "ref_source": "external"}
    inst = instantiate("controller")
    init(inst, values)
    refs = 0.5 * np.sin(0.7 * T * np.arange(150))
    ctrl = Controller(default_config().with_parameters(values))
    got, expected = run_both(inst, ctrl, ctrl.initial_state(), 150, y_refs=refs)
    np.testing.assert_array_equal(got, expected)


def test_tunable_change_mid_run_takes_effect(instantiate):
    inst = instantiate("controller")
    init(inst, QUICK)
    cfg = default_config().with_parameters(QUICK)
    ctrl = Controller(cfg)
    state = ctrl.initial_state()
    a, b = Loop(), Loop()
    np.testing.assert_array_equal(a.run(fmu_step(inst), 80), b.run(core_step(ctrl, state), 80))
    change = {"c[4]": 10.0, "K_max": 100.0}
    inst.set(**change)
    ctrl2 = Controller(cfg.with_parameters(change))
    second = b.run(core_step(ctrl2, state), 80)
    np.testing.assert_array_equal(a.run(fmu_step(inst), 80), second)


# ------------------------------------------------------------------------ FMU state
def test_get_set_and_serialized_state_round_trip_bit_identical(instantiate):
    inst = instantiate("controller")
    init(inst, SHORT)
    n_comm = default_config().with_parameters(SHORT).n_commissioning
    loop = Loop()
    loop.run(fmu_step(inst), n_comm + 20)       # into tracking: RLS, observer, K_hat all moving
    x_saved, k_saved = loop.x.copy(), loop.k
    state = inst.fmu.getFMUstate()
    blob = inst.fmu.serializeFMUstate(state)

    def rest(instance):
        again = Loop(x_saved)
        again.k = k_saved
        return again.run(fmu_step(instance), 80)

    reference = rest(inst)
    inst.fmu.setFMUstate(state)
    np.testing.assert_array_equal(rest(inst), reference)
    restored = inst.fmu.deSerializeFMUstate(blob)
    inst.fmu.setFMUstate(restored)
    np.testing.assert_array_equal(rest(inst), reference)
    assert inst.fmu.serializeFMUstate(restored) == blob

    other = instantiate("controller", name="other")
    init(other, SHORT)
    other.fmu.setFMUstate(other.fmu.deSerializeFMUstate(blob))
    np.testing.assert_array_equal(rest(other), reference)
    for s in (state, restored):
        inst.fmu.freeFMUstate(s)


def test_state_restores_parameters_changed_since(instantiate):
    inst = instantiate("controller")
    init(inst, QUICK)
    loop = Loop()
    loop.run(fmu_step(inst), 20)
    x_saved = loop.x.copy()
    state = inst.fmu.getFMUstate()
    reference = Loop(x_saved, k=20).run(fmu_step(inst), 40)
    inst.fmu.setFMUstate(state)
    inst.set(**{"c[1]": 5.0})
    Loop(x_saved, k=20).run(fmu_step(inst), 10)
    inst.fmu.setFMUstate(state)
    assert inst.get("c[1]") == [default_config().c[0]]
    np.testing.assert_array_equal(Loop(x_saved, k=20).run(fmu_step(inst), 40), reference)


def test_reset_returns_to_the_initial_state(instantiate):
    inst = instantiate("controller")
    init(inst, {**QUICK, "c[1]": 9.0})
    Loop().run(fmu_step(inst), 50)
    inst.fmu.reset()
    init(inst, QUICK)
    assert inst.get("c[1]") == [default_config().c[0]]
    ctrl = Controller(default_config().with_parameters(QUICK))
    got, expected = run_both(inst, ctrl, ctrl.initial_state(), 50)
    np.testing.assert_array_equal(got, expected)


def test_two_instances_are_independent(instantiate):
    a = instantiate("controller", name="a")
    b = instantiate("controller", name="b")
    init(a, QUICK)
    init(b, {**QUICK, "c[2]": 14.0})
    la, lb = Loop(), Loop((-0.2, 0.0, -0.2, 0.0))
    step_a, step_b = fmu_step(a), fmu_step(b)
    ua, ub = [], []
    for _ in range(80):  # interleaved, sample by sample
        ua.extend(la.run(step_a, 1))
        ub.extend(lb.run(step_b, 1))
    ca = Controller(default_config().with_parameters(QUICK))
    cb = Controller(default_config().with_parameters({**QUICK, "c[2]": 14.0}))
    np.testing.assert_array_equal(ua, Loop().run(core_step(ca, ca.initial_state()), 80))
    np.testing.assert_array_equal(
        ub, Loop((-0.2, 0.0, -0.2, 0.0)).run(core_step(cb, cb.initial_state()), 80))


# ------------------------------------------------------------------------ errors
@pytest.mark.parametrize("values,fragment", [
    ({"lam": 1.5}, "lam=1.5"),
    ({"T": -0.01}, "T=-0.01"),
    ({"c[2]": -3.0}, "c"),
    ({"ref_source": "somewhere"}, "ref_source='somewhere'"),
])
def test_invalid_parameter_fails_initialization_with_a_logged_message(instantiate, values,
                                                                       fragment):
    inst = instantiate("controller")
    with pytest.raises(FMICallException) as info:
        init(inst, values)
    assert info.value.status == FMI2_ERROR
    message = inst.messages(FMI2_ERROR)
    assert "fmi2ExitInitializationMode failed" in message and fragment in message, message
    with pytest.raises(FMICallException) as info:        # the instance is in the error state ...
        inst.fmu.doStep(0.0, 0.01)
    assert info.value.status == FMI2_ERROR and "called in state error" in inst.messages()
    inst.fmu.reset()                                     # ... until fmi2Reset
    init(inst, {})
    inst.set(y=0.01)
    inst.fmu.doStep(0.0, 0.01)


def test_unknown_base_configuration_is_refused(instantiate):
    inst = instantiate("controller")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.setString([inst.vr["config"]], ["fastest"])
    with pytest.raises(FMICallException):
        inst.fmu.exitInitializationMode()
    assert "config='fastest'" in inst.messages(FMI2_ERROR)


@pytest.mark.parametrize("bad", [math.inf, -math.inf])
def test_non_finite_measurement_discards_the_step_and_keeps_u(instantiate, bad):
    inst = instantiate("controller")
    init(inst, QUICK)
    ctrl = Controller(default_config().with_parameters(QUICK))
    state = ctrl.initial_state()
    a, b = Loop(), Loop()
    a.run(fmu_step(inst), 20)
    b.run(core_step(ctrl, state), 20)
    u_before = inst.get("u")[0]
    inst.set(y=bad)
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(20 * T, T)
    assert info.value.status == FMI2_DISCARD
    assert inst.get("u") == [u_before] and math.isfinite(u_before)
    assert f"y={bad!r}" in inst.messages(FMI2_ERROR)
    # ... and carries on as if unharmed
    np.testing.assert_array_equal(a.run(fmu_step(inst), 20), b.run(core_step(ctrl, state), 20))


def test_invalid_tunable_and_fixed_changes_mid_run_are_discarded(instantiate):
    inst = instantiate("controller")
    init(inst, QUICK)
    Loop().run(fmu_step(inst), 5)
    inst.set(**{"mu[1]": -1.0})
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(5 * T, T)
    assert info.value.status == FMI2_DISCARD and "mu" in inst.messages(FMI2_ERROR)
    inst.set(**{"mu[1]": default_config().mu[0]})
    inst.set(eta=0.05)                      # fixed
    with pytest.raises(FMICallException):
        inst.fmu.doStep(5 * T, T)
    assert "eta=0.05" in inst.messages(FMI2_ERROR) and "fixed" in inst.messages(FMI2_ERROR)


def test_fmpy_simulate_command_runs_the_controller_standalone(controller_fmu, tmp_path, fmpy_cmd, run):
    """`fmpy simulate NeuroFuzzyController.fmu --output-interval 0.01` with y held at 0 and the
    fixed commissioning excitation (the adaptive one measures that nothing moves, see below): the
    FMU starts at its default start time 0 (commissioning), then starts tracking y_d at
    tracking_start = 10 s with a finite u. (A y that stays constant while y_d moves is a stuck
    sensor: flagged after 0.05 s, bridged on the model for max_missing samples, then refused -- so
    this stops before that.)"""
    out = tmp_path / "out.csv"
    result = run([*fmpy_cmd, "simulate", str(controller_fmu), "--output-interval", "0.01",
                  "--stop-time", "10.3", "--output-file", str(out),
                  "--start-values", "commissioning", "fixed"])
    assert result.returncode == 0, result.stdout + result.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True)
    assert rows["time"][0] == 0.0 and rows["time"][-1] == pytest.approx(10.3)
    assert np.allclose(np.diff(rows["time"]), 0.01)           # the step is the sample period
    assert np.all(np.isfinite(rows["u"]))
    assert np.all(rows["tracking_start"] == 10.0)
    # fmpy simulate records the outputs at the end of each step: the row at t holds the sample of
    # t - h (the row at 10 s is the last commissioning sample), whose time is the output t
    np.testing.assert_allclose(rows["t"][1:], rows["time"][:-1], rtol=0, atol=1e-9)
    assert np.all(rows["phase"][rows["time"] > 10.0 + 1e-9] == 1)
    assert np.all(rows["phase"][rows["time"] < 10.0 + 1e-9] == 0)
    assert rows["y_d"][-1] > 0.001                             # the reference has started
    assert rows["sensor_ok"][-1] == 0.0                        # and y = 0 is flagged as stuck


def test_adaptive_commissioning_stops_when_y_never_changes(instantiate):
    """Default (adaptive) commissioning with y held at 0: the gain probe raises its torque to
    probe_u_max, sees y not change once and stops the run naming a stuck or unconnected sensor (a
    discarded step; the state before it is kept). An arm that moves too little under the probe
    is tests/core/test_family.py's."""
    inst = instantiate("controller")
    init(inst, {}, start_time=-10.0)
    k = 0
    with pytest.raises(FMICallException) as info:
        for k in range(1000):
            inst.set(y=0.0)
            inst.fmu.doStep(-10.0 + k * T, T)
    assert info.value.status == FMI2_DISCARD
    assert 100 < k < 800                                   # during the probe, not at once
    message = inst.messages(FMI2_ERROR)
    assert "measurement y stuck at 0.0" in message and "has not changed once" in message, message


def test_missing_sample_is_bridged_flagged_and_limited(instantiate):
    """NaN on y is a dropped sample: the step succeeds on the observer's model, sensor_ok drops to
    0, u stays finite; more than max_missing in a row is discarded with a message."""
    inst = instantiate("controller")
    init(inst, {**QUICK, "max_missing": 3})
    a = Loop()
    a.run(fmu_step(inst), 20)
    assert inst.get("sensor_ok") == [1.0]
    t = a.k * T
    for j in range(3):
        inst.set(y=math.nan)
        inst.fmu.doStep(t + j * T, T)
        assert inst.get("sensor_ok") == [0.0] and math.isfinite(inst.get("u")[0])
    inst.set(y=math.nan)
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(t + 3 * T, T)
    assert info.value.status == FMI2_DISCARD
    assert "missing (NaN) for 4 consecutive samples" in inst.messages(FMI2_ERROR)
    inst.set(y=0.01)
    inst.fmu.doStep(t + 3 * T, T)
    assert inst.get("sensor_ok") == [1.0]
