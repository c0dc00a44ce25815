"""The adaptive parts of the default configuration, in process: commissioning that adapts to the
arm, noise-dependent smoothing, stuck-sensor re-acquisition and bounded internals."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.engine import metrics
from cosim.scenarios.faults import SensorFault
from cosim.simulate import SCENARIOS, Scenario, simulate
from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ControllerError
from fmu_src.core.excitation import AdaptiveExcitation
from fmu_src.core.noise import LEVELS
from fmu_src.core.stack import Controller
from plant_model.flexible_joint import FlexibleJointParams, step

NOMINAL = FlexibleJointParams()


@pytest.mark.parametrize("plant,rms_max", [
    ({"m_p": 0.2, "m_l": 0.5 * NOMINAL.m_l}, 0.006),               # light: 0.8 N.m would tip it
    ({"m_p": 0.3, "m_l": 0.5 * NOMINAL.m_l, "k": 0.5 * NOMINAL.k, "c_l": 0.3 * NOMINAL.c_l},
     0.006),                                                        # light, soft, undamped
    ({"m_p": 6.0}, 0.006),                                          # heavy
    # heavy and soft: tracked, but 8 times the nominal error (measured 0.023; docs/design.md)
    ({"m_p": 6.0, "k": 0.5 * NOMINAL.k, "m_l": 2.0 * NOMINAL.m_l}, 0.03),
])
def test_commissioning_stays_within_its_bound_and_the_arm_is_tracked(plant, rms_max):
    r = simulate(Scenario("family", 20.0, plant=plant))
    assert r["status"] == "ok", r["message"]
    t, e = r["t"], r["y"] - r["y_d"]
    assert np.max(np.abs(r["y"][t < 0])) <= default_config().y_max
    assert metrics.rms(e[t >= 0]) <= rms_max


def test_the_fixed_excitation_takes_a_light_arm_over_the_top():
    """What row 14 of docs/design.md fixes: the same light arm with the fixed excitation."""
    cfg = default_config().with_parameters({"commissioning": "fixed"})
    r = simulate(Scenario("light", 5.0, plant={"m_p": 0.2, "m_l": 0.5 * NOMINAL.m_l}), cfg)
    assert r["status"] == "failed" and np.max(np.abs(r["y"])) > math.pi


def test_an_arm_the_probe_cannot_move_stops_commissioning_with_the_reason():
    ctrl = Controller(default_config())
    s = ctrl.initial_state()
    with pytest.raises(ControllerError, match="moved .* only .* raise probe_u_max"):
        for k in range(ctrl.n_comm):
            ctrl.step(s, 0.01 + 1e-4 * math.sin(k))   # a sensor that reads, an arm that hardly moves
    assert 0 < s.k < ctrl.n_excite            # stopped during the probe, state kept


def test_a_measurement_that_never_changes_is_a_stuck_sensor():
    ctrl = Controller(default_config())
    s = ctrl.initial_state()
    with pytest.raises(ControllerError, match=r"measurement y stuck at 0.01: it has not changed"):
        for _ in range(ctrl.n_comm):
            ctrl.step(s, 0.01)                 # not one count of change under 20 N.m
    assert 0 < s.k < ctrl.n_excite


def test_bridged_probe_samples_fall_back_to_the_fixed_excitation():
    """Open loop (samples bridged between communication points) measures nothing: commissioning
    runs the fixed excitation from there, and concludes nothing about the arm."""
    ctrl = Controller(default_config())
    s = ctrl.initial_state()
    ctrl.step(s, 0.0)
    u = [ctrl.bridge(s, 0.0) for _ in range(15)]
    assert u == [s.u] * 15                    # bridged samples hold the torque
    for _ in range(ctrl.n_excite - s.k):
        u_k = ctrl.step(s, 0.0, after_gap=True)
        assert u_k == ctrl.excitation((s.k - 1) * ctrl.config.T)
    assert ctrl.step(s, 0.0) == 0.0           # then the quiet settle


def test_leaving_y_max_while_commissioning_is_an_error_saying_so():
    cfg = default_config().with_parameters({"y_max": 0.35})   # just above the probe's 0.3 rad
    r = simulate(Scenario("bound", 1.0), cfg)
    assert r["status"] == "failed" and "left the bound y_max=0.35" in r["message"]
    assert np.max(np.abs(r["y"])) <= 0.45


@pytest.mark.parametrize("noise,quantization,level_min", [(0.0, 0, 0), (1e-4, 0, 3),
                                                          (0.0, 4096, 4)])
def test_the_smoothing_follows_the_measured_noise(monkeypatch, noise, quantization, level_min):
    chosen = []
    original = Controller._smoothing_level
    monkeypatch.setattr(Controller, "_smoothing_level",
                        lambda self, s: chosen.append(original(self, s)) or chosen[-1])
    r = simulate(Scenario("n", 40.0, events=SCENARIOS["a"].events, noise_std=noise,
                          quantization=quantization, seed=1))
    assert r["status"] == "ok", r["message"]
    t = r["t"]
    du = metrics.chatter(r["u"][t >= 0])
    if noise == 0.0 and quantization == 0:
        assert chosen == [0]                          # noise-free: the design as it is
    else:
        assert level_min <= chosen[0] < len(LEVELS)
        assert du <= 1.5                              # 2.2 (1e-4) and 9.8 (encoder) unsmoothed
    assert metrics.rms((r["y"] - r["y_d"])[t >= 0]) <= 0.0075


@pytest.mark.parametrize("counts", [4096, 5000])
def test_a_count_at_the_hand_over_does_not_kick_the_arm(counts):
    """Tracking starts from the identifier's filtered derivatives of y, not from the observer's
    response to the last count (docs/design.md row 21): from the observer's state these encoders
    threw the link 0.12 and 0.14 rad in the first second; measured now 0.002."""
    r = simulate(Scenario("hand-over", 1.0, quantization=counts, seed=1))
    assert r["status"] == "ok", r["message"]
    t, e = r["t"], r["y"] - r["y_d"]
    assert metrics.max_abs(e[t >= 0]) <= 0.01

def test_noise_estimate_of_commissioning():
    for noise in (1e-4, 3e-4, 1e-3):
        ctrl = Controller(default_config())
        s = ctrl.initial_state()
        rng = np.random.default_rng(2)
        x = np.full(4, 0.01)
        for _ in range(150):                          # the probe's first 1.5 s
            u = ctrl.step(s, x[0] + noise * rng.standard_normal())
            x = step(x, u, 0.01, NOMINAL)
        assert AdaptiveExcitation.noise_std(s.comm) == pytest.approx(noise, rel=0.25)


def test_stuck_sensor_is_reacquired_without_a_spike():
    c = (("plant", "y"), ("controller", "y"))
    r = simulate(Scenario("stuck", 40.0, events=SCENARIOS["a"].events,
                          sensor_faults=(SensorFault(*c, freeze=(10.2, 0.5)),)))
    assert r["status"] == "ok", r["message"]
    t, u, e = r["t"], r["u"], r["y"] - r["y_d"]
    # one sample of 11 N.m at re-acquisition (the bridged rates are off); 2700 N.m before
    assert metrics.max_abs(u[(t > 10.2) & (t < 11.5)]) <= 15.0
    assert metrics.max_abs(e[(t > 10.2) & (t < 11.5)]) <= 0.3     # 1.03 rad before the undo
    assert metrics.rms(e[t >= 12.0]) <= 0.006


def test_a_made_up_measurement_keeps_the_internals_bounded_or_stops_naming_them():
    """After a real commissioning y becomes a 1 mrad sine no plant would give: either the
    estimates stay within their bounds, or the controller stops at once naming what ran away."""
    cfg = default_config()
    ctrl = Controller(cfg)
    s = ctrl.initial_state()
    x = np.full(4, 0.01)
    bounds = cfg.x_bound * (2.0 / cfg.eta) ** np.arange(5)
    peak = 0.0
    try:
        for k in range(ctrl.n_comm + 6000):
            y = x[0] if k < ctrl.n_comm else 1e-3 * math.sin(math.pi * k * cfg.T)
            u = ctrl.step(s, y)
            peak = max(peak, float(np.max(np.abs(s.xe) / bounds)))
            x = step(x, u, cfg.T, NOMINAL)
    except ControllerError as exc:
        assert "ran away" in str(exc) and ("x_hat" in str(exc) or "sigma_hat" in str(exc)
                                           or "control u" in str(exc))
    assert peak <= 1.0 and np.all(np.isfinite(s.xe)) and all(np.all(np.isfinite(t))
                                                             for t in s.theta)


@pytest.mark.parametrize("scenario", [
    Scenario("noise", 10.0, noise_std=1e-4, seed=1),                     # a smoothing level > 0
    Scenario("encoder", 10.0, plant={"m_p": 0.4}, noise_std=5e-5, quantization=4096, seed=2),
], ids=["noise", "encoder"])
def test_kernel_equals_the_numpy_path_with_smoothing_and_repeated_samples(scenario):
    """The adaptive excitation, the output filter of a smoothing level and repeated encoder
    counts are added around the compiled step with the numpy path's arithmetic."""
    fast, ref = simulate(scenario), simulate(scenario, use_kernel=False)
    assert fast["status"] == ref["status"] == "ok"
    assert np.max(np.abs(fast["y"] - ref["y"])) <= 1e-10
    assert np.max(np.abs(fast["u"] - ref["u"])) <= 1e-9 * max(1.0, np.max(np.abs(ref["u"])))
