"""Configuration validation, flat parameters, and the explicit controller state."""
import math
import re

import numpy as np
import pytest

from fmu_src.core.configs import paper_config
from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ConfigError, ControllerError
from fmu_src.core.stack import Controller
from fmu_src.core.state import ControllerState
from fmu_src.core.structure import Identified, Known, PlantStructure
from fmu_src.core.anfis import AnfisSpec, MembershipSet
from plant_model import flexible_joint as fj


@pytest.mark.parametrize("name,value,needle", [
    ("lam", 0.0, "lam=0.0: forgetting factor must be in (0, 1]"),
    ("lam", 1.5, "lam=1.5"),
    ("eta", 2.0, "eta=2.0: must satisfy 0 < eta <= 1"),
    ("c[2]", -1.0, "c[2]=-1.0: must be > 0"),
    ("mu[4]", 0.0, "mu[4]=0.0: must be > 0"),
    ("L[5]", -1.0, "L=(5.0, 10.0, 10.0, 5.0, -1.0): s^5 + l1 s^4 + ... must be Hurwitz"),
    ("P0", 0.0, "P0=0.0: initial covariance must be > 0"),
    ("g4.lower", -1.0, "g4 bounds=(-1.0, 150000.0): must not contain 0"),
    ("g4.prior", 1e6, "g4.prior=1000000.0: must lie within the bounds [500.0, 150000.0]"),
    ("f4.a[1,2]", 0.0, "f4.a[1,2]=0.0: must be > 0"),
    ("T", -0.01, "T=-0.01: sample period must be > 0"),
    ("commissioning_time", 0.005, "commissioning_time=0.005: must be >= 0 and a whole number of samples"),
])
def test_invalid_parameters_are_refused_naming_parameter_value_rule(name, value, needle):
    with pytest.raises(ConfigError) as info:
        Controller(default_config().with_parameters({name: value}))
    assert needle in str(info.value)


def test_unknown_parameter_is_refused():
    with pytest.raises(ConfigError, match="no_such: unknown controller parameter"):
        default_config().with_parameters({"no_such": 1.0})


def test_flat_parameters_round_trip():
    cfg = default_config()
    params = cfg.parameters()
    assert params["c[1]"] == 20.0 and params["L[5]"] == 1.0 and params["g4.prior"] == 1e4
    assert cfg.with_parameters(params) == cfg
    changed = cfg.with_parameters({"c[1]": 25.0, "f4.c[1,3]": 0.1})
    assert changed.c[0] == 25.0
    assert changed.structure.f[3].anfis.premises[0].centers[2] == 0.1
    assert "c[1]" in cfg.tunable and "eta" not in cfg.tunable


def test_structure_refuses_non_strict_feedback_dependencies():
    net = AnfisSpec(premises=(MembershipSet(3, (0.0,), (1.0,), (1.0,)),), consequent_signals=(1,))
    with pytest.raises(ConfigError, match=re.escape("f2 input='x3': strict-feedback form lets f2 depend on x1..x2 only")):
        PlantStructure(m=3, f=(Known(0.0), Identified(net), Known(0.0)),
                       g=(Known(1.0), Known(1.0), Known(1.0)))
    with pytest.raises(ConfigError, match="must be Known"):
        PlantStructure(m=2, f=(Known(0.0), None), g=(Known(1.0), Known(1.0)))


def _drive(ctrl, state, x, n):
    """Close the loop with the flexible-joint model for n samples; returns (u, final plant state)."""
    p = fj.FlexibleJointParams()
    us = []
    for _ in range(n):
        u = ctrl.step(state, x[0])
        x = fj.step(x, u, ctrl.config.T, p)
        us.append(u)
    return np.array(us), x


def test_state_copy_and_bytes_round_trip_continue_identically():
    ctrl = Controller(default_config().with_parameters({"commissioning_time": 3.0, "settle_time": 1.0}))
    s = ctrl.initial_state()
    _, x = _drive(ctrl, s, np.full(4, 0.01), 350)      # into tracking (commissioning: 300 samples)
    saved, blob = s.copy(), s.to_bytes()
    a, _ = _drive(ctrl, s, x, 50)
    b, _ = _drive(ctrl, saved, x, 50)
    restored = ControllerState.from_bytes(blob)
    c, _ = _drive(ctrl, restored, x, 50)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    assert np.array_equal(s.P[0], restored.P[0]) and np.array_equal(s.theta[0], restored.theta[0])
    with pytest.raises(ValueError, match="not a serialised controller state"):
        ControllerState.from_bytes(b"garbage")


def test_every_state_field_survives_copy_and_bytes_and_a_copy_shares_no_array():
    """The fields are declared once (ControllerState); copy and the codec walk all of them."""
    from dataclasses import fields

    ctrl = Controller(default_config().with_parameters({"commissioning_time": 3.0, "settle_time": 1.0}))
    s = ctrl.initial_state()
    _drive(ctrl, s, np.full(4, 0.01), 320)
    s.missing, s.frozen, s.freeze_yd, s.id_quiet, s.level = 2, 3, 0.25, 4, 1   # non-defaults
    for other in (s.copy(), ControllerState.from_bytes(s.to_bytes())):
        for f in fields(ControllerState):
            a, b = getattr(s, f.name), getattr(other, f.name)
            if isinstance(a, list):
                assert len(a) == len(b) and all(np.array_equal(x, y, equal_nan=True) and x is not y
                                                for x, y in zip(a, b)), f.name
            elif isinstance(a, np.ndarray):
                assert a.shape == b.shape and np.array_equal(a, b, equal_nan=True), f.name
                assert not np.shares_memory(a, b), f.name
            else:
                assert type(a) is type(b) and (a == b or (a != a and b != b)), f.name
    missing_field = ControllerState.from_bytes  # a blob without one field is refused by name
    blob = s.to_bytes()
    import io
    z = dict(np.load(io.BytesIO(blob)))
    del z["hist"]
    buf = io.BytesIO()
    np.savez(buf, **z)
    with pytest.raises(ValueError, match="not a serialised controller state.*hist"):
        missing_field(buf.getvalue())


def test_infinite_measurement_is_refused_and_state_untouched():
    ctrl = Controller(default_config())
    s = ctrl.initial_state()
    _drive(ctrl, s, np.full(4, 0.01), 20)
    before = s.to_bytes()
    for bad in (float("inf"), float("-inf")):
        with pytest.raises(ControllerError, match="is not finite"):
            ctrl.step(s, bad)
    assert s.to_bytes() == before


def test_missing_samples_are_bridged_then_refused_beyond_max_missing():
    """NaN = a dropped sample: the observer runs open loop, identification pauses, sensor_ok = 0;
    more than max_missing in a row is refused (state untouched)."""
    ctrl = Controller(default_config().with_parameters({"max_missing": 10}))
    s = ctrl.initial_state()
    _, x = _drive(ctrl, s, np.full(4, 0.01), 30)
    theta = s.theta[0].copy()
    for _ in range(10):
        u = ctrl.step(s, float("nan"))
        assert np.isfinite(u) and ctrl.outputs(s)["sensor_ok"] == 0.0
    assert np.array_equal(s.theta[0], theta)          # no identification from made-up data
    before = s.to_bytes()
    with pytest.raises(ControllerError, match="missing \\(NaN\\) for 11 consecutive samples"):
        ctrl.step(s, float("nan"))
    assert s.to_bytes() == before
    ctrl.step(s, float(x[0]))
    assert ctrl.outputs(s)["sensor_ok"] == 1.0 and s.id_quiet == ctrl.config.id_recover - 1
    with pytest.raises(ControllerError, match="first measurement"):
        ctrl.step(ctrl.initial_state(), float("nan"))


def test_paper_configuration_validates_only_as_printed():
    cfg = paper_config()
    assert cfg.as_printed and cfg.L == (10.0, 10.0, 20.0, 20.0)
    with pytest.raises(ConfigError, match="Hurwitz"):
        Controller(cfg.with_parameters({"as_printed": False}))


# ---- bounds of the counts (fmu_src/core/limits.py) -------------------------------------------
@pytest.mark.parametrize("name", ["observer_substeps", "max_missing", "id_recover", "ref_order",
                                  "excitation_n", "excitation_seed"])
def test_every_integer_parameter_is_refused_above_its_bound_with_the_reason(name):
    from fmu_src.core.limits import BOUNDS

    b = BOUNDS[name]
    Controller(default_config().with_parameters({name: b.hi}))        # the bound itself is valid
    for value in (b.hi + 1, 10**12, b.lo - 1):
        with pytest.raises(ConfigError) as info:
            default_config().with_parameters({name: value})
        assert f"{name}={value}: must be an integer in [{b.lo}, {b.hi}] ({b.reason})" \
            == str(info.value)


def test_every_integer_field_of_the_configuration_is_bounded():
    from dataclasses import fields

    from fmu_src.core.configs import INTEGER_PARAMETERS, ControllerConfig
    from fmu_src.core.limits import BOUNDS

    d = default_config()
    ints = {f.name for f in fields(ControllerConfig)
            if isinstance(getattr(d, f.name), int) and not isinstance(getattr(d, f.name), bool)}
    assert ints == set(INTEGER_PARAMETERS) and ints <= set(BOUNDS)


def test_a_huge_reference_order_is_refused_before_anything_is_allocated():
    """ref_order = 10^5 once asked for a 10^5 x 10^5 matrix exponential (74 GiB)."""
    import time

    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"ref_order=100000: must be an integer in \[1, 16\]"):
        default_config().with_parameters({"ref_order": 100_000})
    assert time.perf_counter() - t0 < 0.5


@pytest.mark.parametrize("n,ok", [(16, True), (17, False), (1000, False)])
def test_vsc_weight_count_is_bounded(n, ok):
    from dataclasses import replace

    if ok:
        Controller(replace(default_config(), vsc_weights=(0.5,) * n))
    else:
        with pytest.raises(ConfigError, match=f"vsc_weights has {n} vsc weights: must have "
                                              "between 1 and 16"):
            replace(default_config(), vsc_weights=(0.5,) * n)


def test_structure_order_and_network_sizes_are_bounded():
    prem = MembershipSet(1, (0.0,), (1.0,), (2.0,))
    net = AnfisSpec(premises=(prem,), consequent_signals=(1,))
    f = lambda m: (Known(0.0),) * (m - 1) + (Identified(net),)      # noqa: E731
    g = lambda m: (Known(1.0),) * (m - 1) + (Identified(net, 1.0, 0.5, 2.0),)   # noqa: E731
    PlantStructure(m=15, f=f(15), g=g(15))
    with pytest.raises(ConfigError, match=r"m=16: must be an integer in \[2, 15\]"):
        PlantStructure(m=16, f=f(16), g=g(16))
    with pytest.raises(ConfigError, match="network has 16 consequent signals: must have between "
                                          "0 and 15"):
        AnfisSpec(premises=(prem,), consequent_signals=tuple(range(1, 17)))
    twenty = (0.0,) * 20, (1.0,) * 20, (2.0,) * 20
    with pytest.raises(ConfigError, match="network has 400 rules: must have between 1 and 256"):
        AnfisSpec(premises=(MembershipSet(1, *twenty), MembershipSet(2, *twenty)))
    with pytest.raises(ConfigError, match="network has 300 memberships: must have between 1 and "
                                          "256"):
        AnfisSpec(premises=(MembershipSet(1, (0.0,) * 300, (1.0,) * 300, (2.0,) * 300),))
    with pytest.raises(ConfigError, match="network has 16 premises"):
        AnfisSpec(premises=(prem,) * 16)
    big = AnfisSpec(premises=(MembershipSet(1, (0.0,) * 100, (1.0,) * 100, (2.0,) * 100),),
                    consequent_signals=(1, 2))     # 300 parameters in one equation
    with pytest.raises(ConfigError, match="equation 2 .* has 300 parameters: must have between 1 "
                                          "and 256"):
        PlantStructure(m=2, f=(Known(0.0), Identified(big)), g=(Known(1.0), Known(1.0)))
