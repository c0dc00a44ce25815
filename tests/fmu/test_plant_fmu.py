"""The FlexibleJointPlant FMU: model description, FMPy simulation, agreement with the pure model,
tunable parameters, FMU state, reset and error handling."""
from __future__ import annotations

import csv
import math
import sys
import textwrap

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from plant_model.flexible_joint import FlexibleJointParams, step, true_functions

T = 0.01
SUBSTEPS = 20  # the FMU's default
X0 = np.full(4, 0.01)
STATE = ["x[1]", "x[2]", "x[3]", "x[4]"]
FMI2_DISCARD, FMI2_ERROR = 2, 3


def inputs(n, seed=1):
    rng = np.random.default_rng(seed)
    return 2.0 * np.sin(3.0 * T * np.arange(n)) + 0.5 * rng.standard_normal(n)


def run_fmu(inst, us, t0=0.0):
    """Step with u_k held over [t_k, t_k + T]; returns the states after each step, shape (n, 4)."""
    out = []
    t = t0
    for u in us:
        inst.set(u=u)
        inst.fmu.doStep(t, T)
        t += T
        out.append(inst.get(*STATE))
    return np.array(out)


def run_model(x, us, p):
    out = []
    for u in us:
        x = step(x, u, T, p, SUBSTEPS)
        out.append(x)
    return np.array(out)


# ------------------------------------------------------------------------ model description
def test_fmpy_validate_reports_nothing(plant_fmu):
    assert validate_fmu(str(plant_fmu)) == []


def test_fmutool_check_reports_no_error(plant_fmu, fmutool_cmd, run):
    result = run([*fmutool_cmd, "-input", str(plant_fmu), "-check"])
    output = result.stdout + result.stderr
    assert result.returncode == 0, output
    assert "compliant with FMI-2.0" in output
    assert "No semantic error" in output
    assert not [line for line in output.splitlines() if "ERROR" in line.upper().split("|")[0]], output


def test_model_description_declares_units_parameters_and_state_support(unzipped):
    _, md = unzipped["plant"]
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    de = md.defaultExperiment
    assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == (0.0, 100.0, 0.01)
    by_name = {v.name: v for v in md.modelVariables}
    assert by_name["u"].causality == "input" and by_name["u"].unit == "N.m"
    assert by_name["y"].causality == "output" and by_name["y"].unit == "rad"
    assert [by_name[n].unit for n in STATE] == ["rad", "rad/s", "rad", "rad/s"]
    table_1 = FlexibleJointParams()
    for name in ("a", "b", "J_m", "J_s", "J_l", "J_p", "m_l", "m_p", "k", "d", "c_m", "c_l", "r", "g"):
        v = by_name[name]
        assert v.causality == "parameter" and v.description
        assert float(v.start) == getattr(table_1, name)
        assert v.variability == ("tunable" if name in ("m_p", "k") else "fixed")
    assert by_name["k"].unit == "N.m/rad" and by_name["J_l"].unit == "kg.m2"
    assert [float(by_name[f"x0[{i}]"].start) for i in range(1, 5)] == [0.01] * 4
    assert by_name["substeps"].type == "Integer" and int(by_name["substeps"].start) == SUBSTEPS
    assert all(v.description for v in md.modelVariables)
    # y has no direct feedthrough from u; its initial value depends on x0[1] only.
    out = {u.variable.name: u for u in md.outputs}
    assert out["y"].dependencies == []
    init = {u.variable.name: u for u in md.initialUnknowns}
    assert [d.name for d in init["y"].dependencies] == ["x0[1]"]


# ------------------------------------------------------------------------ simulation
def test_fmpy_simulate_command_with_input_file(plant_fmu, tmp_path, fmpy_cmd, run):
    n = 100
    us = inputs(n)
    input_csv = tmp_path / "input.csv"
    with open(input_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "u"])
        for k, u in enumerate(us):
            w.writerow([repr(k * T), repr(float(u))])
    output_csv = tmp_path / "out.csv"
    result = run([*fmpy_cmd, "simulate", str(plant_fmu), "--output-interval", "0.01",
                  "--input-file", str(input_csv), "--stop-time", repr((n - 1) * T),
                  "--output-file", str(output_csv)])
    assert result.returncode == 0, result.stdout + result.stderr
    rows = np.genfromtxt(output_csv, delimiter=",", names=True)
    assert len(rows) == n
    np.testing.assert_allclose(rows["time"], T * np.arange(n), atol=1e-12)
    expected = np.vstack([X0, run_model(X0, us[:-1], FlexibleJointParams())])
    # FMPy re-samples the input table at its own time points (measured: 3e-15 rad apart).
    np.testing.assert_allclose(rows["y"], expected[:, 0], rtol=0, atol=1e-12)


def test_fmu_steps_match_the_pure_model(instantiate):
    inst = instantiate("plant")
    inst.initialize()
    np.testing.assert_array_equal(inst.get(*STATE), X0)
    us = inputs(300)
    fmu_x = run_fmu(inst, us)
    model_x = run_model(X0, us, FlexibleJointParams())
    assert np.max(np.abs(fmu_x - model_x)) <= 1e-12
    assert inst.get("y") == [fmu_x[-1, 0]]
    truth = true_functions(model_x[-1], FlexibleJointParams())
    for name in ("f2", "g2", "f4", "g4", "alpha", "beta"):
        assert inst.get(name)[0] == pytest.approx(truth[name], rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("j", [2, 5, 10])
def test_steps_that_divide_0_01_s_give_the_0_01_s_states_bit_for_bit(instantiate, j):
    """h = 0.01 s / j: the same RK4 sub-steps as the 0.01 s step (``substeps`` per 0.01 s), so the
    states at the multiples of 0.01 s are the same bits (u held over each 0.01 s)."""
    names = STATE
    us = inputs(60, seed=j)
    coarse, fine = instantiate("plant", name="coarse"), instantiate("plant", name="fine")
    coarse.initialize()
    fine.initialize()
    h = T / j
    for k, u in enumerate(us):
        coarse.set(u=u)
        coarse.fmu.doStep(k * T, T)
        fine.set(u=u)
        for i in range(j):
            fine.fmu.doStep(k * T + i * h, h)
        assert fine.get(*names) == coarse.get(*names), k


def test_any_communication_step_is_integrated_with_bounded_sub_steps(instantiate):
    """Long steps take ceil(h substeps / 0.01 s) sub-steps: a 0.16 s (FMPy's default for a 100 s
    run) or 1 s step stays within 1e-7 of 0.01 s steps; a step of 0.0037 s (not dividing
    0.01 s) agrees with the pure model at ceil(0.0037 * 20 / 0.01) = 8 sub-steps."""
    p = FlexibleJointParams()
    for h in (0.16, 1.0):
        inst = instantiate("plant", name=f"h{h}")
        inst.initialize()
        inst.set(u=1.5)
        inst.fmu.doStep(0.0, h)
        x = X0
        for _ in range(int(round(h / T))):
            x = step(x, 1.5, T, p, SUBSTEPS)
        assert np.max(np.abs(np.array(inst.get(*STATE)) - x)) <= 1e-7, h
    inst = instantiate("plant", name="odd")
    inst.initialize()
    inst.set(u=-0.7)
    inst.fmu.doStep(0.0, 0.0037)
    assert inst.get(*STATE) == step(X0, -0.7, 0.0037, p, 8).tolist()


def test_start_values_before_initialization_take_effect(instantiate):
    inst = instantiate("plant")
    x0 = {"x0[1]": 0.3, "x0[2]": -0.1, "x0[3]": 1.2, "x0[4]": 2.0}
    inst.initialize(m_p=4.0, c_l=0.03, **x0)
    inst.fmu.setInteger([inst.vr["substeps"]], [20])
    np.testing.assert_array_equal(inst.get(*STATE), list(x0.values()))
    us = inputs(50, seed=3)
    p = FlexibleJointParams(m_p=4.0, c_l=0.03)
    np.testing.assert_array_equal(run_fmu(inst, us), run_model(np.array(list(x0.values())), us, p))


@pytest.mark.parametrize("name,value", [("m_p", 4.0), ("k", 13.54)])
def test_tunable_parameter_change_mid_run_takes_effect(instantiate, name, value):
    inst = instantiate("plant")
    inst.initialize()
    us = inputs(200, seed=5)
    first = run_fmu(inst, us[:100])
    inst.set(**{name: value})
    second = run_fmu(inst, us[100:], t0=100 * T)
    p1 = FlexibleJointParams()
    p2 = p1.with_(**{name: value})
    expected_first = run_model(X0, us[:100], p1)
    expected_second = run_model(expected_first[-1], us[100:], p2)
    np.testing.assert_array_equal(first, expected_first)
    np.testing.assert_array_equal(second, expected_second)
    assert inst.get(name) == [value]
    if name == "m_p":
        assert inst.get("g2")[0] == pytest.approx(3.546, abs=5e-4)


# ------------------------------------------------------------------------ FMU state
def test_get_set_and_serialized_state_round_trip_bit_identical(instantiate):
    inst = instantiate("plant")
    inst.initialize()
    us = inputs(150, seed=11)
    run_fmu(inst, us[:100])
    state = inst.fmu.getFMUstate()
    blob = inst.fmu.serializeFMUstate(state)
    reference = run_fmu(inst, us[100:], t0=100 * T)

    inst.set(m_p=3.0)  # state must also restore the tunable parameter
    inst.fmu.setFMUstate(state)
    assert inst.get("m_p") == [1.0]
    again = run_fmu(inst, us[100:], t0=100 * T)
    np.testing.assert_array_equal(again, reference)

    restored = inst.fmu.deSerializeFMUstate(blob)
    inst.fmu.setFMUstate(restored)
    np.testing.assert_array_equal(run_fmu(inst, us[100:], t0=100 * T), reference)
    assert inst.fmu.serializeFMUstate(restored) == blob
    inst.fmu.freeFMUstate(state)
    inst.fmu.freeFMUstate(restored)

    # The bytes also carry the state into another instance of the same FMU.
    other = instantiate("plant", name="other")
    other.initialize()
    other.fmu.setFMUstate(other.fmu.deSerializeFMUstate(blob))
    np.testing.assert_array_equal(run_fmu(other, us[100:], t0=100 * T), reference)
    assert not inst.messages(min_status=FMI2_DISCARD)


def test_state_is_a_copy_not_a_view(instantiate):
    inst = instantiate("plant")
    inst.initialize()
    state = inst.fmu.getFMUstate()
    run_fmu(inst, inputs(20))
    inst.fmu.setFMUstate(state)
    np.testing.assert_array_equal(inst.get(*STATE), X0)
    run_fmu(inst, inputs(20))
    inst.fmu.setFMUstate(state)  # setting the same state twice gives the same state
    np.testing.assert_array_equal(inst.get(*STATE), X0)


def test_reset_returns_to_the_initial_state(instantiate):
    inst = instantiate("plant")
    inst.initialize(m_p=2.0)
    run_fmu(inst, inputs(30))
    inst.fmu.reset()
    inst.initialize()
    np.testing.assert_array_equal(inst.get(*STATE), X0)
    assert inst.get("m_p", "u") == [1.0, 0.0]
    us = inputs(30)
    np.testing.assert_array_equal(run_fmu(inst, us), run_model(X0, us, FlexibleJointParams()))


def test_two_instances_are_independent(instantiate):
    a = instantiate("plant", name="a")
    b = instantiate("plant", name="b")
    a.initialize()
    b.initialize(m_p=4.0)
    us = inputs(100)
    xa = []
    xb = []
    for k, u in enumerate(us):
        a.set(u=u)
        b.set(u=-u)
        a.fmu.doStep(k * T, T)
        b.fmu.doStep(k * T, T)
        xa.append(a.get(*STATE))
        xb.append(b.get(*STATE))
    p = FlexibleJointParams()
    np.testing.assert_array_equal(np.array(xa), run_model(X0, us, p))
    np.testing.assert_array_equal(np.array(xb), run_model(X0, -us, p.with_(m_p=4.0)))


def test_fmu_runs_its_own_bundled_code_and_leaves_host_modules_alone(instantiate, unzipped):
    import fmu_src.fmi.slave as host_support
    import plant_model.flexible_joint as host_module

    # The FMU's binary imports the entry module by its name once per process: an earlier test may
    # have run another extraction of this FMU here (a co-simulation's), whose modules are then
    # reused. Set them aside, so that this instance imports the copies unpacked in ``unzipped``.
    for name in [n for n in sys.modules
                 if n == "nfbc_plant_fmu" or n.startswith("_nfbc_plant_fmu__")]:
        del sys.modules[name]
    path_before = list(sys.path)
    inst = instantiate("plant")
    inst.initialize()
    # The host's modules are untouched; the FMU's copies live under private names.
    assert sys.modules["plant_model.flexible_joint"] is host_module
    assert sys.modules["fmu_src.fmi.slave"] is host_support
    entry = sys.modules["nfbc_plant_fmu"]
    directory, _ = unzipped["plant"]
    assert entry._MODULE.__file__.startswith(str(directory))
    own = entry._OWN_MODULES["plant_model.flexible_joint"]
    assert own is not host_module
    assert sys.modules["_nfbc_plant_fmu__plant_model.flexible_joint"] is own
    assert own.__package__ == "_nfbc_plant_fmu__plant_model"
    # pythonfmu put the FMU's resources directory on sys.path; the entry module took it out.
    assert sys.path == path_before


# ------------------------------------------------------------------------ errors
@pytest.mark.parametrize("name,value,rule", [
    ("k", -1.0, "must be > 0"), ("m_p", -2.0, "must be >= 0"), ("J_l", math.nan, "must be finite"),
    ("x0[2]", math.inf, "must be finite"),
])
def test_invalid_parameter_fails_initialization_with_a_logged_message(instantiate, name, value,
                                                                       rule):
    inst = instantiate("plant")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.set(**{name: value})
    with pytest.raises(FMICallException) as info:
        inst.fmu.exitInitializationMode()
    assert info.value.status == FMI2_ERROR   # an exception of the slave: fmi2Error
    message = inst.messages(min_status=FMI2_ERROR)
    assert f"{name}={value!r}" in message and rule in message, message


@pytest.mark.parametrize("bad", [0, 100_001, 2**31 - 1])
def test_invalid_substeps_fails_initialization(instantiate, bad):
    inst = instantiate("plant", name=f"substeps_{bad}")
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.fmu.setInteger([inst.vr["substeps"]], [bad])
    with pytest.raises(FMICallException):
        inst.fmu.exitInitializationMode()
    assert f"substeps={bad}: must be an integer in [1, 100000]" in inst.messages(FMI2_ERROR)


def test_substeps_range_is_in_the_model_description(unzipped):
    var = next(v for v in unzipped["plant"][1].modelVariables if v.name == "substeps")
    assert (var.min, var.max) == ("1", "100000")


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_discards_the_step_and_keeps_the_state(instantiate, bad):
    inst = instantiate("plant")
    inst.initialize()
    run_fmu(inst, inputs(10))
    before = inst.get(*STATE)
    inst.set(u=bad)
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(10 * T, T)
    assert info.value.status == FMI2_DISCARD
    assert f"u={bad!r}" in inst.messages(FMI2_ERROR)
    assert inst.get(*STATE) == before
    inst.set(u=0.0)
    inst.fmu.doStep(10 * T, T)  # the instance carries on once the input is valid
    assert np.all(np.isfinite(inst.get(*STATE)))


def test_invalid_tunable_value_discards_the_step(instantiate):
    inst = instantiate("plant")
    inst.initialize()
    inst.set(m_p=-1.0)
    with pytest.raises(FMICallException) as info:
        inst.fmu.doStep(0.0, T)
    assert info.value.status == FMI2_DISCARD
    assert "m_p=-1.0" in inst.messages(FMI2_ERROR)
    np.testing.assert_array_equal(inst.get(*STATE), X0)
    inst.set(m_p=4.0)
    inst.fmu.doStep(0.0, T)
    np.testing.assert_array_equal(inst.get(*STATE), step(X0, 0.0, T, FlexibleJointParams(m_p=4.0),
                                                         SUBSTEPS))


def test_fixed_parameter_change_after_initialization_is_refused(instantiate):
    inst = instantiate("plant")
    inst.initialize()
    inst.set(r=6.0)
    with pytest.raises(FMICallException):
        inst.fmu.doStep(0.0, T)
    assert "r=6.0" in inst.messages(FMI2_ERROR) and "fixed" in inst.messages(FMI2_ERROR)


def test_host_survives_misuse(unzipped, run, tmp_path):
    """In a separate process, so that a crash is a failure rather than the end of the test session:
    25 instantiations in one process (pythonfmu 0.7.0's binary crashed at the third), freeing after
    a slave exception (it crashed there too), calls refused in the error state, setting an output,
    foreign and corrupt serialized states."""
    directory, md = unzipped["plant"]
    script = tmp_path / "misuse.py"
    script.write_text(textwrap.dedent(f"""
        import gc, sys
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi1 import FMICallException

        vr = {{v.name: v.valueReference for v in
              __import__("fmpy").read_model_description({str(directory)!r}).modelVariables}}

        def new(i):
            f = FMU2Slave(guid={md.guid!r}, unzipDirectory={str(directory)!r},
                          modelIdentifier="FlexibleJointPlant", instanceName="m%d" % i)
            f.instantiate()
            return f

        def expect_failure(call):
            try:
                call()
            except FMICallException:
                return
            raise AssertionError("expected an FMI error")

        for i in range(25):
            f = new(i)
            f.setupExperiment(startTime=0.0)
            f.enterInitializationMode()
            kind = i % 4
            if kind == 0:
                f.exitInitializationMode()
                f.doStep(0.0, 0.01)
                f.terminate()
            elif kind == 1:
                f.setReal([vr["k"]], [-1.0])
                expect_failure(f.exitInitializationMode)
                expect_failure(f.terminate)          # refused in the error state
            elif kind == 2:
                f.exitInitializationMode()
                expect_failure(lambda: f.setReal([vr["y"]], [1.0]))
            else:
                f.exitInitializationMode()
                expect_failure(lambda: f.deSerializeFMUstate(b"not a state"))
                s0 = f.getFMUstate()
                good = f.serializeFMUstate(s0)
                f.freeFMUstate(s0)
                state = f.deSerializeFMUstate(good[:24] + b"not a state")   # header kept
                expect_failure(lambda: f.setFMUstate(state))
                f.freeFMUstate(state)
            f.fmi2FreeInstance(f.component)
            garbage = [[j] for j in range(2000)]
            gc.collect()
        print("survived")
    """))
    result = run([sys.executable, str(script)])
    assert result.returncode == 0 and "survived" in result.stdout, \
        (result.returncode, result.stdout[-2000:], result.stderr[-2000:])


# ------------------------------------------------------------------------ get_real fast path
def test_get_real_reads_what_each_getter_reads_after_steps_and_restores():
    """The slave's get_real (state outputs from one list per state, the others from their
    getters) gives each variable's getter value, in the order asked, after steps and after a
    restored state; an unknown reference is still refused."""
    from pythonfmu.variables import Real

    from fmu_src.fmi.slave import FmuError
    from plant_model.plant_fmu import FlexibleJointPlant

    s = FlexibleJointPlant(instance_name="p")
    s.setup_experiment(0.0)
    s.enter_initialization_mode()
    s.exit_initialization_mode()
    reals = [vr for vr, v in s.vars.items() if isinstance(v, Real)]
    asked = [reals[::-1], reals[:3], [reals[1], reals[1]]]

    def expected(vrs):
        return [float(s.vars[vr].getter()) for vr in vrs]
    for vrs in asked:
        assert s.get_real(vrs) == expected(vrs)
    saved = None
    for k, u in enumerate(inputs(5)):
        s.set_real([next(vr for vr in reals if s.vars[vr].name == "u")], [float(u)])
        assert s.do_step(k * T, T)
        if k == 2:
            saved = s._get_fmu_state()
        for vrs in asked:
            assert s.get_real(vrs) == expected(vrs)
    before = s.get_real(reals)
    s._set_fmu_state(saved)
    assert s.get_real(reals) == expected(reals) != before
    with pytest.raises(FmuError, match="unknown value reference"):
        s.get_real([max(reals) + 1000])
