"""The DcMotorArm FMU (m = 3 plant): model description, agreement with the pure model, the tunable
link mass, FMU state and error handling."""
from __future__ import annotations

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from nfbc_testing.instances import instantiate as new_instance
from plant_model import dc_motor_arm as dc

T = 0.01
SUBSTEPS = 10   # the FMU's default, that of dc_motor_arm.step and of cosim.simulate
STATE = ["x[1]", "x[2]", "x[3]"]
FMI2_ERROR = 3


@pytest.fixture(scope="module")
def dc_fmu(project_builds, tmp_path_factory):
    return project_builds.dist(tmp_path_factory.mktemp("dist_dc"), ("dc_motor",))["dc_motor"]


@pytest.fixture(scope="module")
def dc_unzipped(dc_fmu, tmp_path_factory):
    return extract(str(dc_fmu), unzipdir=str(tmp_path_factory.mktemp("unzip_dc"))), \
        read_model_description(str(dc_fmu))


@pytest.fixture
def dc_instance(dc_unzipped):
    """Factory of instances (loggingOn, messages kept), freed at the end of the test."""
    created = []

    def make(name="dc"):
        inst = new_instance(*dc_unzipped, name)
        created.append(inst)
        return inst

    yield make
    for inst in created:
        inst.free()


def inputs(n, seed=3):
    rng = np.random.default_rng(seed)
    return 8.0 * np.sin(2.0 * T * np.arange(n)) + 2.0 * rng.standard_normal(n)


def run_fmu(inst, us, t0=0.0):
    out = []
    for k, u in enumerate(us):
        inst.set(u=u)
        inst.fmu.doStep(t0 + k * T, T)
        out.append(inst.get(*STATE))
    return np.array(out)


def run_model(x, us, p):
    out = []
    for u in us:
        x = dc.step(x, u, T, p, SUBSTEPS)
        out.append(x)
    return np.array(out)


def test_fmpy_validate_reports_nothing(dc_fmu):
    assert validate_fmu(str(dc_fmu)) == []


def test_model_description_units_and_parameters(dc_unzipped):
    _, md = dc_unzipped
    assert md.coSimulation.modelIdentifier == "DcMotorArm"
    assert md.coSimulation.canGetAndSetFMUstate and md.coSimulation.canSerializeFMUstate
    by_name = {v.name: v for v in md.modelVariables}
    assert by_name["u"].causality == "input" and by_name["u"].unit == "V"
    assert by_name["y"].causality == "output" and by_name["y"].unit == "rad"
    assert [by_name[n].unit for n in STATE] == ["rad", "rad/s", "A"]
    defaults = dc.DcMotorArmParams()
    units = {"J": "kg.m2", "b": "N.m.s/rad", "K": "N.m/A", "R": "Ohm", "L": "H", "m": "kg",
             "l": "m", "g": "m/s2"}
    for name, unit in units.items():
        v = by_name[name]
        assert v.causality == "parameter" and v.unit == unit and v.description, name
        assert float(v.start) == getattr(defaults, name), name
        assert v.variability == ("tunable" if name == "m" else "fixed"), name
    assert [float(by_name[f"x0[{i}]"].start) for i in (1, 2, 3)] == [0.01] * 3
    assert by_name["substeps"].type == "Integer" and int(by_name["substeps"].start) == SUBSTEPS
    assert {u.name for u in md.unitDefinitions} >= {"V", "A", "Ohm", "H"}


def test_fmu_steps_equal_the_pure_model_and_follow_the_link_mass(dc_instance):
    inst = dc_instance()
    inst.initialize()
    us = inputs(200)
    p = dc.DcMotorArmParams()
    got = run_fmu(inst, us[:100])
    expected = run_model(np.full(3, 0.01), us[:100], p)
    np.testing.assert_array_equal(got, expected)
    inst.set(m=0.1)                                       # tunable: acts from the next step
    got2 = run_fmu(inst, us[100:], t0=100 * T)
    expected2 = run_model(expected[-1], us[100:], p.with_(m=0.1))
    np.testing.assert_array_equal(got2, expected2)
    assert inst.get("y")[0] == got2[-1][0]
    zeta = dc.to_normal_form(got2[-1], p.with_(m=0.1))
    drift, beta = dc.exact_model(p.with_(m=0.1))(zeta)
    assert inst.get("alpha", "beta") == pytest.approx([drift[2], beta], rel=1e-12)


def test_serialized_state_round_trips_bit_identically(dc_instance):
    a = dc_instance("a")
    a.initialize()
    run_fmu(a, inputs(50))
    blob = a.fmu.serializeFMUstate(a.fmu.getFMUstate())
    after = run_fmu(a, inputs(30, seed=9), t0=50 * T)
    b = dc_instance("b")
    b.initialize()
    b.fmu.setFMUstate(b.fmu.deSerializeFMUstate(blob))
    np.testing.assert_array_equal(run_fmu(b, inputs(30, seed=9), t0=50 * T), after)


def test_invalid_parameter_fails_initialization_with_the_reason(dc_instance):
    inst = dc_instance()
    inst.fmu.setupExperiment(startTime=0.0)
    inst.fmu.enterInitializationMode()
    inst.set(R=0.0)
    with pytest.raises(FMICallException):
        inst.fmu.exitInitializationMode()
    assert "plant parameter R=0.0: must be > 0" in inst.messages(FMI2_ERROR)


def test_fixed_parameter_change_discards_the_step(dc_instance):
    inst = dc_instance()
    inst.initialize()
    run_fmu(inst, [1.0])
    before = inst.get(*STATE)
    inst.set(K=0.02)
    with pytest.raises(FMICallException):
        inst.fmu.doStep(T, T)
    assert "plant parameter K=0.02: is fixed" in inst.messages(FMI2_ERROR)
    assert inst.get(*STATE) == before


@pytest.mark.parametrize("j", [2, 5, 10])
def test_steps_that_divide_0_01_s_give_the_0_01_s_states_bit_for_bit(dc_instance, j):
    """h = 0.01 s / j integrates with the sub-steps of the 0.01 s step (``substeps`` per 0.01 s):
    the states at the multiples of 0.01 s are the same bits."""
    coarse, fine = dc_instance("coarse"), dc_instance("fine")
    coarse.initialize()
    fine.initialize()
    us = 6.0 * np.sin(0.3 * np.arange(60)) + 2.0
    h = T / j
    for k, u in enumerate(us):
        coarse.set(u=u)
        coarse.fmu.doStep(k * T, T)
        fine.set(u=u)
        for i in range(j):
            fine.fmu.doStep(k * T + i * h, h)
        assert fine.get(*STATE) == coarse.get(*STATE), k
