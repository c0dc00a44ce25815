"""The discrete PID (fmu_src/core/pid.py) against closed forms, its reference against the adaptive
controller's, and the batched tuning loop (cosim/pid_tuning.py) against the scalar one."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.pid_tuning import batch_plant_step, evaluate_batch, simulate_pid
from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ConfigError
from fmu_src.core.pid import TUNED, PidController, PidGains, pid_step
from fmu_src.core.stack import Controller
from plant_model import dc_motor_arm as dc
from plant_model import flexible_joint as fj

T = 0.01


def run_kernel(g, errors):
    """u_k of pid_step for an error sequence (e_(-1) = e_0, as PidController does)."""
    I = D = 0.0
    e_prev = errors[0]
    us, Is = [], []
    for e in errors:
        u, I_next, D, _ = pid_step(g, T, I, D, e_prev, e)
        us.append(float(u))
        Is.append(I)
        I, e_prev = I_next, e
    return np.array(us), np.array(Is)


def test_step_response_equals_the_closed_form():
    """Error step e0 at sample k0 from rest: u = Kp e0 + Ki T e0 j + Kd e0/(Tf + T) a^j, j = k - k0,
    a = Tf/(Tf + T) (forward-Euler integral, backward-Euler filtered derivative)."""
    g = PidGains(Kp=2.5, Ki=4.0, Kd=0.3, Tf=0.05, Tt=math.inf)
    k0, n, e0 = 5, 200, 0.7
    errors = np.where(np.arange(n) >= k0, e0, 0.0)
    u, _ = run_kernel(g, errors)
    j = np.arange(n - k0)
    a = g.Tf / (g.Tf + T)
    expected = g.Kp * e0 + g.Ki * T * e0 * j + g.Kd * e0 / (g.Tf + T) * a ** j
    np.testing.assert_array_equal(u[:k0], 0.0)
    np.testing.assert_allclose(u[k0:], expected, rtol=1e-12, atol=1e-13)


def test_no_derivative_kick_on_the_first_sample():
    g = PidGains(Kp=1.0, Ki=0.0, Kd=5.0, Tf=0.02, Tt=math.inf)
    u, _ = run_kernel(g, [0.3] * 10)
    np.testing.assert_allclose(u, 0.3, rtol=0, atol=1e-15)


def test_back_calculation_anti_windup_equals_the_closed_form():
    """Saturated at u_max with a constant error: I_(k+1) = I_k (1 - T/Tt) + T (Ki e0 + (u_max -
    Kp e0)/Tt), so I_k = I* + (I_0 - I*) (1 - T/Tt)^k, I* = u_max - Kp e0 + Tt Ki e0; without
    anti-windup the integrator grows as Ki T e0 k."""
    e0, Kp, Ki, Tt, u_max = 2.0, 3.0, 5.0, 0.2, 4.0
    g = PidGains(Kp=Kp, Ki=Ki, Kd=0.0, Tf=0.05, Tt=Tt, u_max=u_max)
    u, I = run_kernel(g, [e0] * 300)
    np.testing.assert_array_equal(u, u_max)
    k = np.arange(300)
    I_star = u_max - Kp * e0 + Tt * Ki * e0
    np.testing.assert_allclose(I, I_star + (0.0 - I_star) * (1 - T / Tt) ** k, rtol=1e-12)
    _, I_wind = run_kernel(g.with_(Tt=math.inf), [e0] * 300)
    np.testing.assert_allclose(I_wind, Ki * T * e0 * k, rtol=1e-12)
    assert I[-1] < 0.2 * I_wind[-1]


def test_kernel_is_elementwise_over_a_batch():
    gains = [PidGains(Kp=kp, Ki=1.0, Kd=0.1, Tf=0.03, Tt=0.5, u_max=1.0) for kp in (0.5, 2.0, 9.0)]
    batch = type("G", (), {k: np.array([getattr(g, k) for g in gains])
                           for k in ("Kp", "Ki", "Kd", "Tf", "Tt")})
    batch.u_max = 1.0
    errors = np.sin(0.1 * np.arange(50))
    one = [run_kernel(g, errors)[0] for g in gains]
    I = D = np.zeros(3)
    e_prev = errors[0]
    for k, e in enumerate(errors):
        u, I, D, _ = pid_step(batch, T, I, D, e_prev, np.full(3, e))
        e_prev = e
        np.testing.assert_array_equal(u, [o[k] for o in one])


@pytest.mark.parametrize("change,needle", [
    ({"Kp": -1.0}, "PID gain Kp=-1.0: must be finite and >= 0"),
    ({"Tf": 0.0}, "PID gain Tf=0.0: must be finite and > 0"),
    ({"Tt": 0.0}, "PID gain Tt=0.0: must be > 0"),
    ({"u_max": -2.0}, "PID gain u_max=-2.0: must be > 0"),
    ({"ff": (1.0, 2.0)}, "PID gain ff=(1.0, 2.0): must be 4 numbers"),
])
def test_invalid_gains_are_refused_with_the_reason(change, needle):
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        TUNED["default"].with_(**change)


def test_reference_is_the_adaptive_controllers():
    """The PID tracks the y_d the adaptive controller tracks (same generator and time base), and
    regulates to 0 before tracking."""
    cfg = default_config().with_parameters({"commissioning_time": 0.5, "settle_time": 0.2})
    pid = PidController.from_config(cfg)
    ps = pid.initial_state()
    ctrl = Controller(cfg)
    cs = ctrl.initial_state()
    for k in range(120):
        y = 0.01
        pid.step(ps, y)
        ctrl.step(cs, y)
        out = pid.outputs(ps)
        assert out["y_d"] == ctrl.outputs(cs)["y_d"], k
        assert out["t"] == pytest.approx(ctrl.outputs(cs)["t"], abs=1e-12)
        assert out["phase"] == (1.0 if k >= 50 else 0.0)
    assert pid.outputs(ps)["y_d"] > 0.05


def test_feed_forward_enters_u():
    cfg = default_config()
    g = TUNED["default"].with_(Kp=0.0, Ki=0.0, Kd=0.0, ff=(1.0, 2.0, 3.0, 4.0), u_max=math.inf)
    pid = PidController.from_config(cfg.with_parameters({"commissioning_time": 0.0,
                                                         "settle_time": 0.0}), g)
    s = pid.initial_state()
    for _ in range(30):
        u = pid.step(s, 0.0)
    assert u == pytest.approx(float(np.dot(g.ff, s.yd)), rel=1e-14) and u != 0.0


def test_batched_plants_equal_the_pure_models():
    rng = np.random.default_rng(4)
    p = fj.FlexibleJointParams(m_p=4.0)
    x = rng.normal(0.0, 1.0, (4, 3))
    u = rng.normal(0.0, 3.0, 3)
    got = batch_plant_step("flexible_joint", x, u, T, p, 20)
    for j in range(3):
        np.testing.assert_allclose(got[:, j], fj.step(x[:, j], float(u[j]), T, p, 20),
                                   rtol=1e-13, atol=1e-13)
    q = dc.DcMotorArmParams(m=0.1)
    x = rng.normal(0.0, 1.0, (3, 2))
    got = batch_plant_step("dc_motor_arm", x, u[:2], T, q, 10)
    for j in range(2):
        np.testing.assert_allclose(got[:, j], dc.step(x[:, j], float(u[j]), T, q, 10),
                                   rtol=1e-13, atol=1e-13)


def test_batched_tuning_loop_equals_the_scalar_loop():
    g = TUNED["default"]
    r = simulate_pid("a", g, stop_time=2.0)
    tr = r["t"] >= 0
    e = (r["y"] - r["y_d"])[tr]
    cand = {k: np.full(2, getattr(g, k)) for k in ("Kp", "Ki", "Kd", "Tf", "Tt")}
    cand["ff"] = np.tile(np.array(g.ff)[:, None], (1, 2))
    m = evaluate_batch("a", cand, g.u_max, stop_time=2.0)
    np.testing.assert_allclose(m["rms_e"], np.sqrt(np.mean(e**2)), rtol=1e-9)
    np.testing.assert_allclose(m["max_abs_u"], np.max(np.abs(r["u"][tr])), rtol=1e-9)
