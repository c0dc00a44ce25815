"""Plants of class (1) of any order: configuration files, the m = 3 DC-motor arm, refusals."""
import tomllib

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from cosim.engine import metrics
from cosim.simulate import simulate
from fmu_src.core.config_file import load_config, parse_config
from fmu_src.core.config_file import DEFAULT_CONFIG_FILE, default_config
from fmu_src.core.errors import ConfigError
from fmu_src.core.stack import Controller
from plant_model import dc_motor_arm as dc

DC_CONFIG = DEFAULT_CONFIG_FILE.parent / "dc_motor_arm.toml"


def test_default_configuration_is_the_shipped_file():
    cfg = load_config(DEFAULT_CONFIG_FILE)
    assert cfg == default_config()
    assert cfg.structure.m == 4 and cfg.structure.identified() == [("f", 4), ("g", 4)]


def test_dc_motor_arm_rk4_matches_solve_ivp():
    p = dc.DcMotorArmParams()
    for x0, u in [((0.1, -0.5, 2.0), 5.0), ((-1.0, 2.0, -3.0), -12.0)]:
        ref = solve_ivp(lambda t, x: dc.derivatives(x, u, p), (0, 0.01), x0, rtol=1e-12, atol=1e-12).y[:, -1]
        assert np.max(np.abs(dc.step(x0, u, 0.01, p) - ref)) < 1e-8


@pytest.mark.slow
def test_m3_plant_tracks_with_the_adaptive_controller_from_its_file():
    cfg = load_config(DC_CONFIG)
    assert cfg.structure.m == 3
    ctrl = Controller(cfg)
    assert set(ctrl.outputs(ctrl.initial_state())) >= {"x_hat[3]", "z[3]", "x_d[3]", "f_hat[3]", "g_hat[3]"}
    r = simulate("dc", cfg)
    assert r["status"] == "ok", r["message"]
    t, e, u = r["t"], r["y"] - r["y_d"], r["u"]
    tr = t >= 0
    assert np.ptp(r["y_d"][tr]) > 0.9                   # swings +-0.5 rad
    assert metrics.rms(e[tr]) <= 0.005
    assert metrics.max_abs(e[tr]) <= 0.05
    assert metrics.max_abs(u[tr]) <= 24.0
    for rec in metrics.recovery_times(t[tr], e[tr], [15.0, 25.0], threshold=0.02):
        assert rec is not None and rec <= 1.0
    # beta = K/(J_t L) was learned from y and u alone (true 1.667 at m = 0.05 kg)
    p = dc.DcMotorArmParams()
    assert r["g_hat[3]"][-1] == pytest.approx(p.K / (p.J_t * p.L), rel=0.05)


def _base():
    return tomllib.loads(DC_CONFIG.read_text())


@pytest.mark.parametrize("edit,needle", [
    (lambda d: d["structure"].update(f=[0.0, "alpha"]), "structure.f=[0.0, 'alpha']: needs 3 entries"),
    (lambda d: d["structure"].update(g=[1.0, 1.0, "gamma"]), "structure.g[3]='gamma': no [networks.gamma] table"),
    (lambda d: d["structure"].update(f=[0.0, 0.0, 0.0], g=[1.0, 1.0, 1.0]), "networks: alpha, beta defined but not used"),
    (lambda d: d["structure"].update(g=[1.0, 0.0, "beta"]), "g2=0.0: a known g_i must be non-zero"),
    (lambda d: d["networks"]["alpha"].update(premises=[{"signal": 3, "centers": [0.0], "widths": [1.0], "exponents": [1.0]}])
     or d["structure"].update(f=[0.0, "alpha", "alpha"]), "f2 input='x3': strict-feedback form lets f2 depend on x1..x2 only"),
    (lambda d: d["networks"]["beta"].pop("lower") and d["networks"]["beta"].pop("upper"), "g3 bounds=(-inf, inf): must not contain 0"),
    (lambda d: d["parameters"].update(colour="red"), "parameters: unknown key(s) colour"),
    (lambda d: d["structure"].update(m=1), "structure.m=1: must be an integer in [2, 15]"),
    (lambda d: d["structure"].update(m=16), "structure.m=16: must be an integer in [2, 15]"),
    # the tables' schema (msgspec): key path, value and rule
    (lambda d: d["networks"]["alpha"].update(bogus=1),
     "networks.alpha: unknown key(s) bogus (allowed: consequent_scales, consequent_signals, lower,"),
    (lambda d: d["networks"]["alpha"].update(order=1.5), "networks.alpha.order=1.5: must be an integer"),
    (lambda d: d["networks"]["alpha"]["premises"][0].update(centers=[0.0, "a"]),
     "networks.alpha.premises[1].centers[2]='a': must be a number, got str"),
    (lambda d: d["networks"]["alpha"]["premises"][0].pop("widths"),
     "networks.alpha.premises[1]: missing widths"),
    (lambda d: d.update(name=5), "name=5: must be a string, got int"),
    (lambda d: d.pop("structure"), "configuration: missing [structure]"),
])
def test_inconsistent_configurations_are_refused_with_the_reason(edit, needle):
    d = _base()
    edit(d)
    with pytest.raises(ConfigError) as info:
        Controller(parse_config(d))
    assert needle in str(info.value)


def test_unreadable_or_malformed_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read configuration"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_config(bad)
