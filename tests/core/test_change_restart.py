"""Directional forgetting, change detection and the estimator restart after a plant change."""
import math

import numpy as np
import pytest

from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ConfigError
from fmu_src.core.identifier import ChangeDetector, filter_transient_basis
from fmu_src.core.rls import rls_update
from fmu_src.core.stack import Controller
from fmu_src.core.state import ControllerState
from fmu_src.core.svf import StateVariableFilter
from plant_model import flexible_joint as fj


def test_directional_forgetting_without_forgetting_is_ordinary_rls():
    rng = np.random.default_rng(5)
    n = 5
    a, Pa = np.zeros(n), 10.0 * np.eye(n)
    b, Pb = np.zeros(n), 10.0 * np.eye(n)
    for _ in range(100):
        phi, y = rng.normal(size=n), float(rng.normal())
        rls_update(a, Pa, phi, y, 1.0)
        rls_update(b, Pb, phi, y, 1.0, forgetting="directional")
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Pb, Pa, rtol=1e-10, atol=1e-14)


def test_directional_forgetting_forgets_only_along_the_regressor():
    lam, n = 0.95, 4
    theta, P = np.zeros(n), np.eye(n)
    phi = np.array([1.0, 0.0, 0.0, 0.0])
    for _ in range(2000):
        rls_update(theta, P, phi, 1.0, lam, forgetting="directional")
    assert phi @ P @ phi == pytest.approx((1 - lam) / lam, rel=1e-9)
    np.testing.assert_allclose(P[1:, 1:], np.eye(n - 1))   # unexcited directions: no wind-up
    # exponential forgetting with the same data winds the unexcited directions up
    P_ef = np.eye(n)
    for _ in range(200):
        rls_update(np.zeros(n), P_ef, phi, 1.0, lam)
    assert np.linalg.eigvalsh(P_ef)[-1] > 1e3


def test_unknown_forgetting_is_refused():
    with pytest.raises(ValueError, match="forgetting='uniform'"):
        rls_update(np.zeros(2), np.eye(2), np.ones(2), 1.0, 0.99, forgetting="uniform")


def test_free_response_of_the_filter_lies_in_the_transient_basis():
    lam, T, n = 40.0, 0.01, 5
    svf = StateVariableFilter(n, lam, T, "foh")
    w = np.array([0.3, -2.0, 50.0, -900.0, 4e4])        # state at the change, input zero after it
    rows, cols = [], []
    for k in range(1, 60):
        w = svf.Phi @ w
        rows.append(svf.derivatives(w, 0.0))             # filtered signal and its n derivatives
        cols.append(filter_transient_basis(lam, n, k * T))
    rows, B = np.array(rows), np.array(cols)
    for j in range(n + 1):
        coef, *_ = np.linalg.lstsq(B, rows[:, j], rcond=None)
        resid = rows[:, j] - B @ coef
        assert np.max(np.abs(resid)) <= 1e-9 * max(1.0, np.max(np.abs(rows[:, j])))


def test_transient_basis_values():
    b = filter_transient_basis(40.0, 5, 0.05)
    x = 2.0
    np.testing.assert_allclose(b, [x**j * math.exp(-x) / math.factorial(j) for j in range(5)])


def test_change_detector_ignores_steady_errors_and_flags_a_jump():
    det = ChangeDetector(threshold=3.0, floor=0.03, window=1.0, T=0.01)
    rng = np.random.default_rng(0)
    level = math.nan
    for _ in range(500):
        change, level = det.test(0.01 * rng.normal(), level)
        assert not change
    before = level
    change, level = det.test(0.5, level)
    assert change
    assert level <= (1 - 0.01) * before + 0.01 * (3.0 * math.sqrt(before) + 0.03) ** 2 + 1e-15


@pytest.mark.parametrize("name,value,needle", [
    ("change_threshold", -1.0, "change_threshold=-1.0: must be >= 0 and finite"),
    ("change_floor", 0.0, "change_floor=0.0: must be > 0 and finite"),
    ("change_window", 0.001, "change_window=0.001: must be finite and >= the sample period"),
    ("change_restart_time", 0.0, "change_restart_time=0.0: must be finite and >= the sample period"),
    ("change_holdoff", 0.5, "change_holdoff=0.5: must be finite and >= change_restart_time=1.0"),
    ("change_P0", 0.0, "change_P0=0.0: initial covariance must be > 0"),
    ("track_forgetting", "uniform", "track_forgetting='uniform': must be 'exponential' or"),
    ("track_adapt", "g", "track_adapt='g': must be 'all', 'f', 'constants', 'constants+g' or"),
    ("id_data", "observer", "change_threshold=3.0: change detection works on filter data"),
])
def test_invalid_change_parameters_are_refused(name, value, needle):
    with pytest.raises(ConfigError) as info:
        Controller(default_config().with_parameters({name: value}))
    assert needle in str(info.value)


def _drive(ctrl, state, x, n, p):
    for _ in range(n):
        u = ctrl.step(state, x[0])
        x = fj.step(x, u, ctrl.config.T, p)
    return x


def test_payload_step_is_detected_and_a_restart_survives_copy_and_bytes():
    ctrl = Controller(default_config().with_parameters({"commissioning_time": 3.0,
                                                        "settle_time": 1.0}))
    s = ctrl.initial_state()
    p1 = fj.FlexibleJointParams()
    x = _drive(ctrl, s, np.full(4, 0.01), 500, p1)       # 2 s of tracking
    assert s.k_change == -1
    p4 = p1.with_(m_p=4.0)
    x = _drive(ctrl, s, x, 10, p4)
    assert s.k_change >= 0                               # the payload step was seen
    n_act = len(ctrl.active[0])
    assert s.P[0].shape == (n_act + ctrl.m + 1,) * 2     # restart with the transient terms
    saved, blob = s.copy(), s.to_bytes()
    restored = ControllerState.from_bytes(blob)
    ends = []
    for st in (s, saved, restored):
        _drive(ctrl, st, x.copy(), 150, p4)              # through the end of the restart
        ends.append(st)
    for other in ends[1:]:
        np.testing.assert_array_equal(other.theta[0], ends[0].theta[0])
        np.testing.assert_array_equal(other.P[0], ends[0].P[0])
        assert other.u == ends[0].u
    assert ends[0].P[0].shape == (n_act, n_act)          # transient terms dropped afterwards


def test_restart_covariance_of_beta_follows_its_size(monkeypatch):
    """A restart releases beta's consequent by change_P0 max(1, RESTART_G_FACTOR (v / v_prior)^2)
    (v its value at the start of tracking), the f rule constants by change_P0."""
    from fmu_src.core import restarts
    ctrl = Controller(default_config().with_parameters({"commissioning_time": 3.0,
                                                        "settle_time": 1.0}))
    s = ctrl.initial_state()
    _drive(ctrl, s, np.full(4, 0.01), 500, fj.FlexibleJointParams())
    assert s.k_change == -1 and math.isfinite(s.id_level)
    monkeypatch.setattr(restarts, "rls_update", lambda *a, **k: None)   # the restart's P0 alone
    cons = ctrl.restart_active[:-(ctrl.m + 1)]
    g = cons >= ctrl.models[0].nf
    assert g.sum() == 1
    prior = ctrl.theta_prior[0][cons[g]]
    P0 = ctrl.per_sample.change_P0
    for v, factor in ((1.4, restarts.RESTART_G_FACTOR * 1.4 ** 2), (0.5, 1.0)):
        st = s.copy()
        st.theta_ref[0][cons[g]] = v * prior
        phi = np.ones_like(st.theta[0])
        assert ctrl._change_and_restart(st, phi, 1e6)                    # a change, flagged
        assert st.k_change == st.k
        d = np.diag(st.P[0])[:len(cons)]
        assert d[g] == pytest.approx(P0 * factor)
        assert np.all(d[~g] == P0)
