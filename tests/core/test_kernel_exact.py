"""The exact-model baseline on the compiled kernel: the plants' normal forms written in
``_kernel.c`` (model kinds of its descriptor, told their parameters) give the numpy path's
numbers, and a descriptor out of range is refused before anything is read.

The bounds. Where the two paths compute the same real numbers in a different order (numpy's
BLAS sums against the kernel's left-to-right loops, libm's sincos against sin and cos), they
differ by rounding: a few eps relative to the magnitudes involved, carried through the step. How
far rounding-sized differences carry is measured, not assumed: the numpy path is run again from
its inputs changed by 4 eps relative (random signs), and the kernel is allowed 16 times that
effect plus 1e-12 of each quantity's scale (as tests/reliability/test_parameters_hypothesis.py
does for the identified model). A closed loop carries them over the whole run in the same way:
its probe is the numpy run from the plant's initial state changed by 4 eps relative.
"""
from __future__ import annotations

import ctypes
import math
from dataclasses import fields

import numpy as np
import pytest

from fmu_src.core import kernel
from fmu_src.core.config_file import DEFAULT_CONFIG_FILE, load_config
from fmu_src.core.errors import ConfigError, ControllerError
from fmu_src.core.stack import Controller
from plant_model import dc_motor_arm as dc
from plant_model import flexible_joint as fj
from plant_model import normal_form

from nfbc_testing.kernel_parity import EPS, STATE_ARRAYS, atol, perturbed, three_steps

lib = kernel.load()
pytestmark = pytest.mark.skipif(lib is None, reason="no C compiler: the numpy path runs")

# plant -> (configuration file, parameters, exact model factory, plant step, sub-steps per 0.01 s,
#           told change (sample, values) as the scenarios make it)
PLANTS = {
    "flexible_joint": ("flexible_joint.toml", fj.FlexibleJointParams, normal_form.exact_model,
                       fj.step, 20, {"m_p": 4.0, "k": 5.0}),
    "dc_motor_arm": ("dc_motor_arm.toml", dc.DcMotorArmParams, dc.exact_model, dc.step, 10,
                     {"m": 0.1}),
}


class Told:
    """A told plant model whose parameters change (as the exact FMU's: a new model object)."""

    def __init__(self, factory, p):
        self.factory = factory
        self.tell(p)

    def tell(self, p):
        self.p, self.model = p, self.factory(p)

    def __call__(self, zeta):
        return self.model(zeta)

    @property
    def kernel_plant(self):
        return self.model.kernel_plant


def _setup(plant):
    name, cls, factory, step, sub, change = PLANTS[plant]
    cfg = load_config(DEFAULT_CONFIG_FILE.parent / name)
    return cfg, cls(), factory, step, sub, change


# ---- the declared kinds are the plants' ----------------------------------------------------------

def test_the_kernels_plant_kinds_are_the_plants_parameters():
    """Names, order and rules of the told parameters (declared once, in _kernel.c) are the
    parameter classes' (their validation: > 0 where the class requires it, >= 0 elsewhere)."""
    assert lib.kinds["flexible_joint"][1] == 4 and lib.kinds["dc_motor_arm"][1] == 3
    positive = {"flexible_joint": {"J_m", "J_s", "J_l", "m_l", "k", "r", "a"},
                "dc_motor_arm": {"J", "K", "R", "L"}}
    for kind, cls in (("flexible_joint", fj.FlexibleJointParams),
                      ("dc_motor_arm", dc.DcMotorArmParams)):
        declared = lib.plant_params[kind]
        assert sorted(n for n, _ in declared) == sorted(f.name for f in fields(cls))
        assert {n for n, rule in declared if rule == "P"} == positive[kind]
        for name, rule in declared:         # the class refuses what the kernel refuses
            with pytest.raises((ValueError, TypeError)):
                cls(**{name: -1.0 if rule == "N" else 0.0})


# ---- the model itself ---------------------------------------------------------------------------

def _family(plant, rng):
    """Told parameters of the envelope study's family (cosim/studies/envelope.toml ranges)."""
    base = PLANTS[plant][1]()
    if plant == "flexible_joint":
        return base.with_(m_p=math.exp(rng.uniform(math.log(0.2), math.log(6.0))),
                          k=base.k * rng.uniform(0.5, 2), m_l=base.m_l * rng.uniform(0.5, 2),
                          J_l=base.J_l * rng.uniform(0.5, 2), c_l=base.c_l * rng.uniform(0.3, 4),
                          c_m=base.c_m * rng.uniform(0.3, 4), J_m=base.J_m * rng.uniform(0.7, 1.3),
                          d=base.d * rng.uniform(0.7, 1.3))
    return base.with_(m=base.m * rng.uniform(0.2, 4), b=base.b * rng.uniform(0.3, 4),
                      J=base.J * rng.uniform(0.7, 1.3))


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_the_kernels_exact_model_is_the_python_model(plant):
    """alpha(zeta), beta of the kernel against plant_model's exact_model, over the family and
    the normal-form states a run visits (and beyond), to the rounding bound of the module
    docstring (the probe: the Python model at zeta changed by 4 eps relative)."""
    cfg, p, factory, *_ = _setup(plant)
    ctrl = Controller(cfg, model=factory(p))
    km, m = ctrl.kernel, ctrl.m
    assert km is not None and km.exact is not None
    theta = ctrl.models[0].theta0.copy()
    rng = np.random.default_rng(11)
    scale = np.array([1.5, 10.0, 100.0, 2000.0])[:m]
    for _ in range(200):
        told = Told(factory, _family(plant, rng))
        km.exact = told
        zeta = rng.uniform(-1.0, 1.0, m) * scale
        drift, beta = told(zeta)
        a, b = km.law(theta, zeta)
        probe = told(zeta * (1 + 4 * EPS * rng.choice([-1.0, 1.0], m)))[0][m - 1]
        bound = 16 * abs(probe - drift[m - 1]) + 1e-12 * max(1.0, abs(drift[m - 1]))
        assert abs(a - drift[m - 1]) <= bound, (told.p, zeta, a, drift[m - 1])
        assert abs(b - beta) <= 4 * EPS * abs(beta)
        # the identified f_hat, g_hat (diagnostics) are still the networks'
        f_id, g_id = km.last(theta, zeta)
        mdl = ctrl.models[0]
        assert f_id == pytest.approx(mdl.f_value(zeta, theta), rel=1e-12, abs=1e-12)
        assert g_id == pytest.approx(mdl.g_value(zeta, theta), rel=1e-12, abs=1e-12)


# ---- one step, from the same state ----------------------------------------------------------------

@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_the_kernel_and_the_numpy_exact_path_take_the_same_step(plant):
    """Closed loop on the plant with the exact model on the kernel; at samples of commissioning,
    of the start of tracking, of tracking and after a told-parameter change mid-run (flexible
    joint: m_p and k; DC-motor arm: m), one sample from the same state on the kernel and on the
    numpy path: u and every array of the state agree to the bound of the module docstring.
    And the kernel takes the ordinary samples (the numpy path only the first sample, the start
    of tracking, and a detected change with its restart)."""
    cfg, p, factory, step, sub, change = _setup(plant)
    told = Told(factory, p)
    fast = Controller(cfg, model=told)
    ref = Controller(cfg, model=told, use_kernel=False)
    assert fast.fast is not None and ref.kernel is None
    n_comm = fast.n_comm
    k_change = n_comm + 300
    n = k_change + 200
    ks = (set(range(1, 6)) | set(range(fast.n_excite - 2, fast.n_excite + 3))
          | set(range(n_comm - 2, n_comm + 4)) | {n_comm + 150}
          | set(range(k_change, k_change + 4)) | {n - 1})
    numpy_samples, counted = [], [None]
    original = fast._step

    def counting(state, *args, **kw):
        if state is counted[0]:
            numpy_samples.append(state.k)
        return original(state, *args, **kw)
    fast._step = counting
    state = counted[0] = fast.initial_state()
    x = np.full(4 if plant == "flexible_joint" else 3, 0.01)
    rng = np.random.default_rng(3)
    compared = 0
    for k in range(n):
        if k == k_change:
            told.tell(told.p.with_(**change))
        y = float(x[0])
        if k in ks:
            _same_step(fast, ref, state, y, rng)
            compared += 1
        u = fast.step(state, y)
        x = step(x, u, cfg.T, told.p, sub)
    assert compared == len(ks)
    assert numpy_samples[:2] == [0, n_comm]
    # the rest: at most two detected changes (the told one), each with its restart
    runs, rest = [], numpy_samples[2:]
    for k in rest:
        if runs and k == runs[-1][-1] + 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    assert len(runs) <= 2 and all(len(r) <= fast.n_restart + 2 for r in runs), numpy_samples
    assert all(r[0] >= k_change for r in runs), numpy_samples


def _same_step(fast, ref, state, y, rng):
    states, us = three_steps(fast, ref, state, y, perturbed(state, rng))
    uf, ur, ud = us
    assert not isinstance(ur, ControllerError) and not isinstance(ud, ControllerError), us
    assert not isinstance(uf, ControllerError), uf
    bound = 1e-12 * max(1.0, abs(ur)) + 16 * abs(ud - ur)
    assert abs(uf - ur) <= bound, (state.k, uf, ur, bound)
    sf, sr, sd = states
    for name in STATE_ARRAYS:
        a, b, c = (getattr(s, name) for s in (sf, sr, sd))
        a, b, c = (a[0], b[0], c[0]) if name in ("theta", "P") else (a, b, c)
        assert np.array_equal(np.isnan(a), np.isnan(b)), (state.k, name, a, b)
        finite = np.isfinite(b)
        if not finite.any():
            continue
        tol = atol(b, c, finite)
        assert np.max(np.abs(a[finite] - b[finite])) <= tol, (state.k, name, a, b, tol)
    assert (sf.k, sf.phase, sf.id_quiet, sf.k_change) == (sr.k, sr.phase, sr.id_quiet, sr.k_change)


# ---- a whole run -------------------------------------------------------------------------------

def _closed_loop(cfg, p, factory, step, sub, change, use_kernel, n, k_change, x0):
    told = Told(factory, p)
    ctrl = Controller(cfg, model=told, use_kernel=use_kernel)
    state = ctrl.initial_state()
    x = np.array(x0, float)
    ys, us = np.empty(n), np.empty(n)
    for k in range(n):
        if k == k_change:
            told.tell(told.p.with_(**change))
        ys[k] = y = float(x[0])
        us[k] = u = ctrl.step(state, y)
        x = step(x, u, cfg.T, told.p, sub)
    return ys, us, ctrl


@pytest.mark.slow
@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_a_whole_exact_run_on_the_kernel_is_the_numpy_run(plant):
    """The anchor's closed loop (commissioning, tracking, a told change as scenario (a) and the
    dc-motor-arm scenario make it, 8 s after tracking starts): the kernel's y and u are the numpy
    path's, to 16 times how far the loop moves from a plant initial state changed by 4 eps
    relative (measured on the kernel: the same loop, the numpy one is the slow one), plus 1e-12
    of the scale."""
    cfg, p, factory, step, sub, change = _setup(plant)
    n_comm = cfg.n_commissioning
    k_change = n_comm + 500
    n = k_change + 300
    m = 4 if plant == "flexible_joint" else 3
    x0 = np.full(m, 0.01)
    yk, uk, fast = _closed_loop(cfg, p, factory, step, sub, change, True, n, k_change, x0)
    yr, ur, _ = _closed_loop(cfg, p, factory, step, sub, change, False, n, k_change, x0)
    yd, ud, _ = _closed_loop(cfg, p, factory, step, sub, change, True, n, k_change,
                             x0 * (1 + 4 * EPS * np.array([1.0, -1.0, 1.0, -1.0][:m])))
    assert fast.fast is not None
    bound_y = 16 * np.max(np.abs(yd - yr)) + 1e-12 * np.max(np.abs(yr))
    bound_u = 16 * np.max(np.abs(ud - ur)) + 1e-12 * np.max(np.abs(ur))
    assert np.max(np.abs(yk - yr)) <= bound_y, (np.max(np.abs(yk - yr)), bound_y)
    assert np.max(np.abs(uk - ur)) <= bound_u, (np.max(np.abs(uk - ur)), bound_u)
    assert np.max(np.abs(yr[n_comm:])) < 1.6           # it is a real run: tracking, not diverging


# ---- descriptors out of range are refused -------------------------------------------------------

def _exact_kernel(plant):
    cfg, p, factory, *_ = _setup(plant)
    told = Told(factory, p)
    ctrl = Controller(cfg, model=told)
    return ctrl, ctrl.kernel, told


@pytest.mark.parametrize("plant, name, value, message", [
    ("flexible_joint", "J_m", math.nan, r"told parameter J_m=nan: must be finite and > 0"),
    ("flexible_joint", "k", 0.0, r"told parameter k=0.0: must be finite and > 0"),
    ("flexible_joint", "m_p", -1.0, r"told parameter m_p=-1.0: must be finite and >= 0"),
    ("flexible_joint", "c_l", math.inf, r"told parameter c_l=inf: must be finite and >= 0"),
    ("dc_motor_arm", "J", 0.0, r"told parameter J=0.0: must be finite and > 0"),
    ("dc_motor_arm", "L", -math.inf, r"told parameter L=-inf: must be finite and > 0"),
    ("flexible_joint", "r", 1e-300, r"normal form is singular"),      # k / r^2 overflows
])
def test_told_parameters_out_of_range_are_refused_and_change_nothing(plant, name, value, message):
    ctrl, km, told = _exact_kernel(plant)
    theta = ctrl.models[0].theta0.copy()
    x = np.linspace(0.1, 0.4, ctrl.m)
    before = km.law(theta, x)
    values = dict(told.kernel_plant[1], **{name: value})
    with pytest.raises(ConfigError, match=message):
        km.tell((told.kernel_plant[0], values))
    assert km.law(theta, x) == before                     # the descriptor kept its parameters
    with pytest.raises(ConfigError, match="told parameters"):
        km.tell((told.kernel_plant[0], {k: v for k, v in values.items() if k != name}))
    with pytest.raises(ConfigError, match="must be a real number"):
        km.tell((told.kernel_plant[0], dict(values, **{name: "1.0"})))
    other = "dc_motor_arm" if plant == "flexible_joint" else "flexible_joint"
    with pytest.raises(ConfigError, match="is not the descriptor's"):
        km.tell((other, told.kernel_plant[1]))


@pytest.mark.parametrize("plant", sorted(PLANTS))
def test_the_kernel_refuses_a_bad_descriptor_before_reading(plant):
    """Written directly into the descriptor (as a careless caller could), every field out of
    range makes the entry points refuse (code 3) with nothing written, and nfbc_model_check
    names the parameter."""
    ctrl, km, told = _exact_kernel(plant)
    d = km.descriptor
    theta = ctrl.models[0].theta0.copy()
    xe = np.linspace(0.1, 0.3, km.n)
    params = lib.plant_params[plant]
    bad = ctypes.c_int32()

    def refused():
        a = xe.copy()
        rc = lib.nfbc_observer_advance(km.address, theta.ctypes.data, theta.size, a.ctypes.data,
                                       a.size, 0.1, 0.12, 0.5, ctrl.config.T, 2, 0)
        xi = xe[:km.m].copy()
        rc2 = lib.nfbc_model_advance(km.address, theta.ctypes.data, theta.size, xi.ctypes.data,
                                     xi.size, 0.5, ctrl.config.T, 2)
        return rc == 3 and rc2 == 3 and np.array_equal(a, xe) and np.array_equal(xi, xe[:km.m])

    saved = list(d.plant), d.n_plant, d.kind
    assert not refused() and lib.nfbc_model_check(km.address, ctypes.byref(bad)) == 0
    for i, (name, rule) in enumerate(params):
        for v in (math.nan, math.inf, -1e-300, 0.0 if rule == "P" else -0.5):
            d.plant[i] = v
            assert refused(), (name, v)
            assert lib.nfbc_model_check(km.address, ctypes.byref(bad)) == 2 and bad.value == i
        d.plant[i] = saved[0][i]
    for n_plant in (-1, 0, len(params) - 1, len(params) + 1, lib.max_plant + 1, 2**31 - 1):
        d.n_plant = n_plant
        assert refused(), n_plant
        assert lib.nfbc_model_check(km.address, ctypes.byref(bad)) == 2 and bad.value == -2
    d.n_plant = saved[1]
    for kind in (-1, len(lib.kinds), 2**31 - 1, lib.kinds[
            "dc_motor_arm" if plant == "flexible_joint" else "flexible_joint"][0]):
        d.kind = kind                        # another kind: another order and parameter count
        assert refused(), kind
    d.kind = saved[2]
    d.f[0] = 0.5                             # not the normal form's chain
    assert refused()
    d.f[0] = 0.0
    assert not refused()
