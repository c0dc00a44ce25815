"""Scenario dc-motor-arm (m = 3 plant, fmu_src/configs/dc_motor_arm.toml) through the FMPy master,
from freshly built FMUs: it tracks, and it reproduces the in-process loop."""
import numpy as np
import pytest

from cosim.engine import metrics
from cosim.engine.run import run
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario


@pytest.fixture(scope="module")
def dc_run(project_dist, tmp_path_factory):
    root = project_dist("controller", "dc_motor", name="project_dc")
    out = tmp_path_factory.mktemp("dc-motor-arm")
    plan = bind(load_scenario("dc-motor-arm", root=root))
    assert plan.order == ("controller", "plant")
    assert [(e.t_applied, e.target.qualified, e.value) for e in plan.events] == \
        [(15.0, "plant.m", 0.1), (25.0, "plant.m", 0.05)]
    outcome, _ = run(plan, out)
    assert outcome.status == "ok", outcome.message
    return read_result(out)


@pytest.mark.slow
def test_dc_motor_arm_tracks(dc_run):
    """Thresholds, over tracking time 0..40 s, recomputed from result.csv: RMS e <= 0.005 rad,
    max |e| <= 0.05 rad, max |u| <= 24 V (the configuration's drive limit), recovery to
    |e| < 0.02 rad within 1 s after each link-mass step."""
    d = dc_run
    assert len(d) == 5400                                   # -14 s .. 40 s
    tr = d["time"] >= -1e-9
    t, e, u = d["time"][tr], (d["y"] - d["y_d"])[tr], d["u"][tr]
    assert np.ptp(d["y_d"][tr]) > 0.9                       # y_d swings +-0.5 rad
    assert metrics.rms(e) <= 0.005
    assert metrics.max_abs(e) <= 0.05
    assert metrics.max_abs(u) <= 24.0
    for rec in metrics.recovery_times(t, e, [15.0, 25.0], threshold=0.02):
        assert rec is not None and rec <= 1.0


@pytest.mark.slow
def test_dc_motor_arm_fmu_loop_equals_the_in_process_loop(dc_run):
    from cosim.simulate import simulate
    from fmu_src.core.config_file import load_config
    from fmu_src.core.config_file import DEFAULT_CONFIG_FILE

    ref = simulate("dc", load_config(DEFAULT_CONFIG_FILE.parent / "dc_motor_arm.toml"))
    assert ref["status"] == "ok", ref["message"]
    d = dc_run
    n = len(d)
    np.testing.assert_allclose(d["time"], ref["t"][:n], rtol=0, atol=1e-9)
    assert np.max(np.abs(d["y"] - ref["y"][:n])) <= 1e-9
    assert np.max(np.abs(d["u"] - ref["u"][:n])) <= 1e-9
