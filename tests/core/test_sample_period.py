"""A configurable sample period T: the design re-discretised (configs.PerSample), the paper's two
scenarios tracked at T = 0.005, 0.002 and 0.001 s at least as well as at 0.01 s, and the periods
it cannot work at refused with the reason.

The closed loops run in the in-process simulator with the compiled kernel (the FMU runs the same
core: tests/fmu/test_sampling.py); the full figures, FMU runs included, are in
benchmarks/sample_period.py and docs/design.md.
"""
import math

import numpy as np
import pytest

from cosim.engine import metrics
from cosim.simulate import simulate
from fmu_src.core.configs import T_REF
from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ConfigError

pytestmark = pytest.mark.slow

# RMS e at T = 0.01 s (docs/design.md): scenario a over 0-40 s, scenario b over 50-100 s
AT_T_REF = {"a": (0.0, 40.0, 0.0050), "b": (50.0, 100.0, 0.0011)}


def _rms(r, t0, t1):
    t = r["t"]
    m = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
    return metrics.rms((r["y"] - r["y_d"])[m])


@pytest.mark.parametrize("T", [0.005, 0.002, 0.001])
@pytest.mark.parametrize("scenario", ["a", "b"])
def test_finer_periods_track_the_paper_scenarios_no_worse(T, scenario):
    r = simulate(scenario, default_config().with_parameters({"T": T}))
    assert r["status"] == "ok", r["message"]
    t0, t1, bound = AT_T_REF[scenario]
    assert r["t"][-1] == pytest.approx(t1)
    assert np.all(np.diff(r["t"]) == pytest.approx(T))
    assert _rms(r, t0, t1) <= bound


def test_per_sample_parameters_are_rescaled_and_unchanged_at_the_reference_period():
    d = default_config()
    ps = d.per_sample
    assert d.T == T_REF
    assert (ps.lam, ps.p_min, ps.P0, ps.id_recover, ps.max_missing, ps.observer_substeps) == \
        (d.lam, d.p_min, d.P0, d.id_recover, d.max_missing, d.observer_substeps)
    fine = d.with_parameters({"T": 0.001}).per_sample
    assert fine.lam == pytest.approx(d.lam ** 0.1, rel=1e-15)         # the same memory [s]
    assert fine.track_lam == pytest.approx(d.track_lam ** 0.1, rel=1e-15)
    assert (fine.p_min, fine.p_max) == pytest.approx((d.p_min / 10, d.p_max / 10))
    assert (fine.P0, fine.change_P0) == pytest.approx((d.P0 / 10, d.change_P0 / 10))
    assert (fine.id_recover, fine.max_missing) == (10 * d.id_recover, 10 * d.max_missing)
    assert fine.observer_substeps == 1             # RK4 steps of at most T_REF / 4
    assert d.with_parameters({"T": 0.005}).per_sample.observer_substeps == 2


def test_without_rescaling_the_finer_period_diverges_in_commissioning():
    """Why the rescaling: the same per-sample values at T = 0.001 s forget 10 times faster per
    second and clip P at a 10 times larger gain per second; the identified model runs away and
    an observer running on it diverges within 0.2 s of commissioning. Shown with the fixed
    commissioning whose observer runs on the identified model (the design the rescaling was
    measured on); the default observer runs on the prior model while commissioning and, there,
    tracked without the rescaling too (scenario b, 20 s at 1 ms: RMS e 0.00037)."""
    d = default_config().with_parameters({
        "commissioning": "fixed", "observer_model_while_commissioning": True,
        "extrapolate_rules": False, "du_noise": math.inf})
    q = 0.1
    undone = {"T": 0.001, "lam": d.lam ** (1 / q), "track_lam": d.track_lam ** (1 / q),
              "p_min": d.p_min / q, "p_max": d.p_max / q, "P0": d.P0 / q,
              "track_p_min": d.track_p_min / q, "track_p_max": d.track_p_max / q,
              "track_P0": d.track_P0 / q, "change_P0": d.change_P0 / q}
    cfg = d.with_parameters(undone)
    assert cfg.per_sample.lam == pytest.approx(d.lam, rel=1e-12)   # as before re-discretising
    r = simulate("b", cfg, stop_time=1.0)
    assert r["status"] == "failed" and r["t"][-1] < -9.0


@pytest.mark.parametrize("values,words", [
    ({"T": 0.02}, ["T=0.02", "eta=0.01", "T <= 0.01"]),
    ({"T": 0.05, "eta": 0.05}, ["T=0.05", "c_i T", "T < 0.05"]),
])
def test_periods_that_cannot_work_are_refused_with_the_reason(values, words):
    with pytest.raises(ConfigError) as info:
        default_config().with_parameters(values)
    for w in words:
        assert w in str(info.value), (w, str(info.value))


def test_a_slower_period_with_its_observer_time_constant_tracks():
    """T = 0.02 s is accepted with eta = 0.02 (and tracks, less well than at 0.01 s)."""
    r = simulate("a", default_config().with_parameters({"T": 0.02, "eta": 0.02}))
    assert r["status"] == "ok", r["message"]
    assert _rms(r, 0.0, 40.0) <= 0.01
    assert math.isfinite(float(np.max(np.abs(r["u"]))))
