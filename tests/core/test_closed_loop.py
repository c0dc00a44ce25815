"""Closed-loop figures of the default configuration and the failure of the paper as printed.

Every figure is recomputed here from the trajectory of the in-process simulator (sample period
0.01 s, zero-order hold on u, e = y - y_d, chatter = RMS of u_k - u_(k-1)).
"""
import dataclasses

import numpy as np
import pytest

from cosim.engine import metrics
from cosim.simulate import simulate
from fmu_src.core.configs import paper_config
from fmu_src.core.config_file import default_config
from fmu_src.core.excitation import RISE_OMEGA

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def run_b():
    return simulate("b", default_config())


@pytest.fixture(scope="module")
def run_a():
    return simulate("a", default_config())


def _window(r, t0, t1=np.inf):
    t = r["t"]
    m = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    return t[m], (r["y"] - r["y_d"])[m], r["u"][m]


REFERENCE = np.load(__import__("pathlib").Path(__file__).with_name("data") / "reference_trajectories.npz")


@pytest.mark.parametrize("name", ["a", "b"])
def test_trajectory_equals_the_recorded_reference(run_a, run_b, name):
    """Regression: optimisations (compiled kernel, scalar plant) keep the trajectory to 1e-12 rad."""
    r = {"a": run_a, "b": run_b}[name]
    ref_y = REFERENCE[f"{name}_y"]
    assert len(r["y"]) == len(ref_y)
    assert np.max(np.abs(r["y"] - ref_y)) <= 1e-12


def test_scenario_b_tracking_figures(run_b):
    assert run_b["status"] == "ok", run_b["message"]
    assert run_b["t"][-1] == pytest.approx(100.0)
    _, e, u = _window(run_b, 50.0, 100.0)
    assert metrics.rms(e) <= 3e-3
    assert metrics.max_abs(e) <= 0.015
    assert metrics.chatter(u) <= 0.02
    _, _, u_all = _window(run_b, 0.0)
    assert metrics.max_abs(u_all) <= 5.0


def test_scenario_a_tracking_figures(run_a):
    assert run_a["status"] == "ok", run_a["message"]
    assert run_a["t"][-1] == pytest.approx(40.0)
    t, e, u = _window(run_a, 0.0, 40.0)
    assert metrics.rms(e) <= 0.015
    assert metrics.max_abs(u) <= 15.0
    for rec in metrics.recovery_times(t, e, [15.0, 25.0], threshold=0.05):
        assert rec is not None and rec <= 1.0
    # the payload really changed in the plant
    assert run_a["m_p"][np.searchsorted(run_a["t"], 20.0)] == 4.0


def test_commissioning_runs_at_negative_times_with_bounded_excitation(run_a):
    t, phase, u = run_a["t"], run_a["phase"], run_a["u"]
    cfg = default_config()
    assert t[0] == pytest.approx(-cfg.commissioning_time)
    assert np.all(phase[t < 0] == 0) and np.all(phase[t >= 0] == 1)
    # the construction bound of the design amplitudes: multisine lines of RMS excitation_rms
    # (amplitude excitation_rms sqrt(2/n)), each times its rise r_j (excitation.RISE_OMEGA), plus the bias
    omega = np.geomspace(cfg.excitation_omega_min, cfg.excitation_omega_max, cfg.excitation_n)
    rise = np.maximum(1.0, omega / RISE_OMEGA)
    bound = cfg.excitation_rms * np.sqrt(2 / cfg.excitation_n) * rise.sum() + cfg.bias_amplitude
    assert np.max(np.abs(u[t < 0])) <= bound
    assert np.all(u[(t < 0) & (t >= -cfg.settle_time + 0.01)] == 0.0)


def test_identifier_earns_its_place(run_a):
    """Measured: 0.0046 rad with the identifier (change detection and restart), 0.0098 without."""
    off = simulate("a", dataclasses.replace(default_config(), identify=False,
                                            commissioning_time=0.0, settle_time=0.0))
    _, e_on, _ = _window(run_a, 0.0, 40.0)
    _, e_off, _ = _window(off, 0.0, 40.0)
    assert metrics.rms(e_off) >= 2.0 * metrics.rms(e_on)


def test_paper_as_printed_fails_at_the_first_sample():
    """Pins the failure: Theta0 = 0 makes g2_hat = g4_hat = 0 and the control law divides by zero."""
    r = simulate("a", paper_config())
    assert r["status"] == "failed"
    assert "t=0.00 s" in r["message"] and "not finite" in r["message"]
    assert len(r["t"]) == 0


def test_paper_with_a_nonzero_prior_and_hurwitz_gain_still_diverges():
    """The paper's scheme with its two simplest errata fixed (prior g_hat, Hurwitz L) still fails:
    the identification from the observer's own estimates is circular."""
    cfg = paper_config().with_parameters({"g2.prior": 7.0, "g4.prior": 1900.0, "L[1]": 4.0,
                                          "L[2]": 6.0, "L[3]": 4.0, "L[4]": 1.0})
    r = simulate("a", dataclasses.replace(cfg, as_printed=True), stop_time=5.0)
    assert r["status"] == "failed"
    assert r["t"][-1] < 5.0
