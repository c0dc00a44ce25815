"""The FMI layer (fmu_src/fmi/) without an FMU: the serialised state format and the modelDescription."""
import math
import pickle

import numpy as np
import pytest
from pythonfmu.enums import Fmi2Causality

from fmu_src.fmi.slave import ProjectSlave
from fmu_src.fmi.state_codec import decode_state, encode_state


def test_state_round_trip_is_bit_identical_for_arrays_and_scalars():
    rng = np.random.default_rng(3)
    weird = np.array([0.0, -0.0, math.inf, -math.inf, math.nan, 5e-324, 1.0 + 2**-52])
    state = {
        "x": rng.standard_normal(4),
        "P": [rng.standard_normal((3, 3)), np.eye(2, dtype=np.float32)],
        "F": np.asfortranarray(rng.standard_normal((2, 3))),
        "weird": weird,
        "ints": np.arange(5, dtype=np.int64),
        "n": 7, "flag": True, "name": "plant", "blob": b"\x00\x01", "none": None,
        "pair": (1.5, "a"), "nested": {"k": [np.float64(0.1), np.int32(3)]},
        "scalar": np.float64(1) / 3,  # np.float64 is a float subclass: must not pickle as numpy
    }
    back = decode_state(encode_state(state))
    for key in ("x", "ints"):
        np.testing.assert_array_equal(back[key], state[key])
        assert back[key].dtype == state[key].dtype
    assert back["weird"].tobytes() == weird.tobytes()  # NaN payload and signed zero kept
    assert back["P"][1].dtype == np.float32
    np.testing.assert_array_equal(back["F"], state["F"])
    assert back["pair"] == (1.5, "a") and back["nested"]["k"] == [0.1, 3]
    assert back["scalar"] == state["scalar"] and type(back["scalar"]) is float
    assert {k: back[k] for k in ("n", "flag", "name", "blob", "none")} == \
        {"n": 7, "flag": True, "name": "plant", "blob": b"\x00\x01", "none": None}
    back["x"][0] = 99.0  # decoded arrays are writable copies
    assert encode_state(state) == encode_state(state)


def test_state_refuses_objects_that_are_not_plain_data():
    with pytest.raises(TypeError, match=r"state\['obj'\]"):
        encode_state({"obj": object()})
    with pytest.raises(TypeError, match="object arrays"):
        encode_state({"a": np.array([object()])})


def test_decoding_refuses_foreign_and_malicious_bytes():
    with pytest.raises(ValueError, match="not a serialised state"):
        decode_state(b"garbage")
    good = encode_state({"x": 1.0})
    with pytest.raises(ValueError, match="corrupt"):
        decode_state(good[:-3])
    # A pickle that would call a function on loading is refused, not executed.
    magic = good[: good.index(b"\x80")]
    evil = magic + pickle.dumps((1, {"x": print}))
    with pytest.raises(ValueError, match="not allowed"):
        decode_state(evil)


class _Tiny(ProjectSlave):
    state_attributes = ("x",)

    def __init__(self, **kw):
        super().__init__(**kw)
        self.x = np.zeros(2)
        self.gain = 2.0
        self.real("gain", causality=Fmi2Causality.parameter, unit="1/s", min=0.0,
                  description="a gain")
        self.real_array("x", "x", 2, causality=Fmi2Causality.output, unit=["rad", "rad/s"],
                        description="state {i}", initial_depends=lambda i: ["gain"])

    def initialize(self):
        pass

    def advance(self, t, h):
        self.x = self.x + h * self.gain


def test_model_description_of_a_small_slave():
    root = _Tiny(instance_name="t").to_xml()
    tags = [child.tag for child in root]
    assert tags.index("CoSimulation") < tags.index("UnitDefinitions") < tags.index("ModelVariables")
    cs = root.find("CoSimulation")
    assert cs.get("canGetAndSetFMUstate") == "true" and cs.get("canSerializeFMUstate") == "true"
    units = {u.get("name"): dict(u.find("BaseUnit").attrib) for u in root.iter("Unit")}
    assert units == {"1/s": {"s": "-1"}, "rad": {"rad": "1"}, "rad/s": {"rad": "1", "s": "-1"}}
    variables = root.find("ModelVariables")
    names = [v.get("name") for v in variables]
    assert names == ["gain", "x[1]", "x[2]"]
    assert variables[0][0].attrib == {"start": "2.0", "unit": "1/s", "min": "0.0"}
    assert variables[2].get("description") == "state 2"
    outputs = root.find("ModelStructure/Outputs")
    assert [(u.get("index"), u.get("dependencies")) for u in outputs] == [("2", ""), ("3", "")]
    initial = root.find("ModelStructure/InitialUnknowns")
    assert [(u.get("index"), u.get("dependencies")) for u in initial] == [("2", "1"), ("3", "1")]
    de = root.find("DefaultExperiment").attrib
    assert de == {"startTime": "0.0", "stopTime": "100.0", "stepSize": "0.01"}


def test_unknown_unit_and_dependency_are_build_errors():
    slave = _Tiny(instance_name="t")
    with pytest.raises(ValueError, match="unit 'furlong'"):
        slave.real("z", causality=Fmi2Causality.output, unit="furlong", description="z")
    slave.real("w", causality=Fmi2Causality.output, description="w", getter=lambda: 0.0,
               initial_depends=["nothing"])
    with pytest.raises(ValueError, match="dependency 'nothing'"):
        slave.to_xml()


def test_step_errors_become_a_discard_with_a_logged_message():
    slave = _Tiny(instance_name="t")
    slave.exit_initialization_mode()
    slave.gain = "not a number"
    assert slave.do_step(0.0, 0.1) is False
    assert "discarded" in slave.log_queue[-1].msg and slave.log_queue[-1].status == 3
    np.testing.assert_array_equal(slave.x, [0.0, 0.0])  # state kept
    slave.gain = 1.0
    assert slave.do_step(0.0, 0.1) is True and slave.time == pytest.approx(0.1)


def test_state_hooks_copy_arrays():
    slave = _Tiny(instance_name="t")
    slave.exit_initialization_mode()
    state = slave._get_fmu_state()
    slave.do_step(0.0, 1.0)
    slave._set_fmu_state(state)
    np.testing.assert_array_equal(slave.x, [0.0, 0.0])
    slave.x[0] = 5.0  # in-place change after a restore must not reach the stored state
    slave._set_fmu_state(state)
    assert slave.x[0] == 0.0
    blob = _Tiny._fmu_state_to_bytes(state)
    slave.do_step(0.0, 1.0)
    slave._set_fmu_state(_Tiny._fmu_state_from_bytes(blob))
    np.testing.assert_array_equal(slave.x, [0.0, 0.0])


def test_real_get_and_set_fast_path_keeps_pythonfmu_semantics():
    from fmu_src.fmi.slave import FmuError

    slave = _Tiny(instance_name="t")
    gain, x1, x2 = 0, 1, 2  # value references in registration order
    assert slave.get_real([x2, gain, x1]) == [0.0, 2.0, 0.0]
    slave.set_real([gain], [3.5])
    assert slave.gain == 3.5 and slave.get_real([gain]) == [3.5]
    # a variable registered after the first get/set is found (the lookup is rebuilt)
    slave.extra = 7.0
    slave.real("extra", causality=Fmi2Causality.parameter, description="late")
    assert slave.get_real([3]) == [7.0]
    slave.set_real([3], [8.0])
    assert slave.extra == 8.0
    slave.integer("count", causality=Fmi2Causality.parameter, description="an Integer")
    slave.count = 1
    # errors: the value reference or type named, logged, raised as FmuError (fmi2Fatal)
    for call, match in [(lambda: slave.get_real([999]), "fmi2GetReal: unknown value reference 999"),
                        (lambda: slave.get_real([4]), "is not of type Real"),
                        (lambda: slave.set_real([x1], [1.0]), "x\\[1\\] cannot be set")]:
        with pytest.raises(FmuError, match=match):
            call()
        assert slave.log_queue[-1].status == 3
    # a failing reference in the middle: the values before it are set, as by pythonfmu
    with pytest.raises(FmuError, match="unknown value reference 999"):
        slave.set_real([gain, 999, 3], [1.25, 0.0, 9.0])
    assert slave.gain == 1.25 and slave.extra == 8.0


def test_integer_get_fast_path_keeps_pythonfmu_semantics():
    from fmu_src.fmi.slave import FmuError

    slave = _Tiny(instance_name="t")
    slave.count = 4
    slave.integer("count", causality=Fmi2Causality.parameter, description="an Integer")
    count = 3                                   # after gain, x[1], x[2]
    assert slave.get_integer([count]) == [4]
    slave.count = 5
    assert slave.get_integer([count, count]) == [5, 5]
    slave.steps = 9                              # registered after the first get: found
    slave.integer("steps", causality=Fmi2Causality.parameter, description="late")
    assert slave.get_integer([4, count]) == [9, 5]
    for call, match in [(lambda: slave.get_integer([999]), "fmi2GetInteger: unknown value reference 999"),
                        (lambda: slave.get_integer([0]), "is not of type Integer")]:
        with pytest.raises(FmuError, match=match):
            call()
        assert slave.log_queue[-1].status == 3
