"""Bad input at the FMU boundary: arbitrary floats on the inputs, calls out of order, fixed parameters
changed after initialisation, unknown value references and wrong types. Every one ends in an FMI
status with a logged message: fmi2Discard for a step the slave refuses (state kept), fmi2Error for a
call out of order (refused by the FMU binary's state table, nothing changed) and for an exception
of the slave (the instance is then in the error state); no Python traceback reaches the host, and
the controller's u is never NaN.

Already covered elsewhere (not repeated): +-Inf on y and NaN bridging (tests/fmu/test_controller_fmu.py),
a wrong communication step, invalid tunable values mid-run, the plant's misuse in a subprocess
(tests/fmu/test_plant_fmu.py::test_host_survives_misuse)."""
from __future__ import annotations

import math

import pytest
from fmpy.fmi1 import FMICallException
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nfbc_testing.instances import FMI2_DISCARD, FMI2_ERROR, finite
from nfbc_testing.instances import instantiate as new_instance

T = 0.01
QUICK = {"commissioning_time": 0.0, "settle_time": 0.0}   # track from the first sample
SETTINGS = dict(deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# Any double, weighted towards the awkward ones.
AWKWARD = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1.7976931348623157e308, 5e-324,
                     -0.0, 1e10, -1e6]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-0.5, max_value=0.5),               # plausible measurements
)


def _step(inst, t):
    """doStep; returns the FMI status (0 OK, 2 Discard; anything else fails the test)."""
    n_logs = len(inst.logs)
    try:
        inst.call("doStep", t, T)
    except FMICallException as exc:
        assert exc.status == FMI2_DISCARD, (exc.status, inst.messages(0))
        new = [m for s, _, m in inst.logs[n_logs:] if s >= FMI2_ERROR]
        assert new, "a discarded step must log why"
        return exc.status
    return 0


@settings(max_examples=25, **SETTINGS)
@given(ys=st.lists(AWKWARD, min_size=1, max_size=8), external=st.booleans(),
       y_refs=st.lists(AWKWARD, min_size=8, max_size=8))
def test_any_measurement_gives_ok_or_discard_and_a_finite_u(unpacked, ys, external, y_refs):
    inst = new_instance(*unpacked["controller"], "prop", min_status=FMI2_ERROR)
    try:
        inst.initialize(values={**QUICK, "ref_source": "external" if external else "internal"})
        k = 0
        for j, y in enumerate([0.0, *ys]):
            u_before = inst.get("u")[0]
            inst.set(y=y, y_ref=y_refs[j % len(y_refs)] if external else 0.0)
            status = _step(inst, k * T)
            u = inst.get("u")[0]
            assert math.isfinite(u), (y, status, inst.messages())
            if status == FMI2_DISCARD:
                assert u == u_before                       # state kept
            else:
                k += 1
    finally:
        inst.free()


@settings(max_examples=20, **SETTINGS)
@given(us=st.lists(AWKWARD, min_size=1, max_size=8))
def test_any_torque_gives_ok_or_discard_and_a_finite_plant_state(unpacked, us):
    inst = new_instance(*unpacked["plant"], "prop", min_status=FMI2_ERROR)
    names = ["y", "x[1]", "x[2]", "x[3]", "x[4]"]
    try:
        inst.initialize()
        k = 0
        for u in us:
            before = inst.get(*names)
            inst.set(u=u)
            status = _step(inst, k * T)
            after = inst.get(*names)
            assert finite(after), (u, status, inst.messages())
            if status == FMI2_DISCARD:
                assert after == before
            else:
                k += 1
    finally:
        inst.free()


# ------------------------------------------------------------------------ calls out of order
def _refused(inst, call, *args, state):
    """``call`` is refused with fmi2Error and a message naming the instance's state."""
    with pytest.raises(FMICallException) as info:
        inst.call(call, *args)
    assert info.value.status == FMI2_ERROR
    name = f"fmi2{call[0].upper()}{call[1:]}"
    assert f"{name} called in state {state}; allowed in: " in inst.messages(), inst.messages()


@pytest.mark.parametrize("which", ["controller", "plant"])
def test_step_before_initialization_and_after_terminate_is_refused(instantiate, which, capfd):
    output = "u" if which == "controller" else "y"
    inst = instantiate(which)
    _refused(inst, "doStep", 0.0, T, state="instantiated")
    _refused(inst, "getReal", [inst.vr[output]], state="instantiated")   # FMI 2.0: not before
    inst.call("setupExperiment", None, 0.0)                               # initialization mode
    inst.call("enterInitializationMode")
    assert finite(inst.get(output))                    # what a master's initial sweeps read
    _refused(inst, "doStep", 0.0, T, state="initializationMode")
    if which == "controller":
        for name, value in QUICK.items():
            inst.set_value(name, value)
    inst.call("exitInitializationMode")

    fresh = instantiate(which, name="fresh")
    fresh.initialize(values=QUICK if which == "controller" else None)
    for a in (inst, fresh):                            # the refused calls left no trace
        a.set(**({"y": 0.01} if which == "controller" else {"u": 0.5}))
        a.call("doStep", 0.0, T)
    assert inst.get(output) == fresh.get(output)

    inst.call("terminate")
    held = inst.get(output)
    _refused(inst, "doStep", T, T, state="terminated")
    assert inst.get(output) == held and finite(held)
    inst.call("reset")                                 # a reset instance is new again
    inst.initialize(values=QUICK if which == "controller" else None)
    inst.call("doStep", 0.0, T)
    assert finite(inst.get(output))
    assert "Traceback" not in "".join(capfd.readouterr())


@pytest.mark.parametrize("call", ["enterInitializationMode", "exitInitializationMode"])
def test_initialization_again_without_reset_is_refused(instantiate, call, capfd):
    """Before: a second fmi2ExitInitializationMode silently re-initialised a running controller.
    Now the call is refused and the run goes on as if it had not been made."""
    inst, fresh = instantiate("controller"), instantiate("controller", name="fresh")
    for a in (inst, fresh):
        a.initialize(values=QUICK)
        a.set(y=0.01)
        a.call("doStep", 0.0, T)
    _refused(inst, call, state="stepComplete")
    for a in (inst, fresh):
        a.set(y=0.02)
        a.call("doStep", T, T)
    assert inst.get("u") == fresh.get("u")
    assert "Traceback" not in "".join(capfd.readouterr())


# ------------------------------------------------------------------------ fixed parameters
@pytest.mark.parametrize("name,value", [
    ("L[2]", 11.0), ("observer_substeps", 3), ("rls_normalize", False), ("track_adapt", "all"),
    ("config", "paper"),
], ids=["Real", "Integer", "Boolean", "String", "config"])
def test_fixed_parameter_set_after_initialization_discards_until_restored(instantiate, name,
                                                                          value):
    inst = instantiate("controller")
    inst.initialize(values=QUICK)
    var = inst.variables[name]
    original = {"Real": "getReal", "Integer": "getInteger", "Boolean": "getBoolean",
                "String": "getString"}[var.type]
    before = inst.call(original, [var.valueReference])[0]
    for k in range(3):
        inst.set(y=0.01 * k)
        inst.call("doStep", k * T, T)
    u = inst.get("u")
    inst.set_value(name, value)                        # accepted by fmi2Set* ...
    inst.set(y=0.03)
    with pytest.raises(FMICallException) as info:      # ... refused by the next step
        inst.call("doStep", 3 * T, T)
    assert info.value.status == FMI2_DISCARD
    assert f"{name}={value!r}: is fixed" in inst.messages(), inst.messages()
    assert inst.get("u") == u and finite(u)
    inst.set_value(name, before.decode() if isinstance(before, bytes) else before)
    inst.call("doStep", 3 * T, T)                      # restored: the run goes on
    assert finite(inst.get("u"))


# ------------------------------------------------------------------------ references and types
CASES = {
    "setReal an unknown reference": (lambda i: i.call("setReal", [999_999], [1.0]),
                                     "fmi2SetReal: unknown value reference 999999"),
    "getReal an unknown reference": (lambda i: i.call("getReal", [999_999]),
                                     "fmi2GetReal: unknown value reference 999999"),
    "setReal on an Integer": (lambda i: i.call("setReal", [i.vr["observer_substeps"]], [4.5]),
                              "is not of type Real"),
    "setInteger on a Real": (lambda i: i.call("setInteger", [i.vr["c[1]"]], [3]),
                             "is not of type Integer"),
    "setReal an output": (lambda i: i.call("setReal", [i.vr["u"]], [1.0]),
                          "variable u cannot be set"),
    "deSerializeFMUstate of foreign bytes": (
        lambda i: i.call("deSerializeFMUstate", b"\x00" * 64),
        "not a state serialised by this FMU binary"),
    "setFMUstate of a corrupt payload": (
        lambda i: i.call("setFMUstate", i.call("deSerializeFMUstate",
                                               _serialized(i)[:24] + b"\x00" * 64)),
        "not a serialised state"),
}


def _serialized(inst) -> bytes:
    state = inst.call("getFMUstate")
    data = inst.call("serializeFMUstate", state)
    inst.call("freeFMUstate", state)
    return data


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_references_and_types_are_errors_with_a_message(instantiate, case, capfd):
    call, fragment = CASES[case]
    inst = instantiate("controller")
    inst.initialize(values=QUICK)
    with pytest.raises(FMICallException) as info:
        call(inst)
    assert info.value.status == FMI2_ERROR
    assert fragment in inst.messages(), inst.messages()
    assert "Traceback" not in "".join(capfd.readouterr())
