"""Property-based tests over the controller's parameters, generated from the FMU's model description
and the validation rules of fmu_src/core (ControllerConfig.__post_init__, Observer, BacksteppingGains,
Reference, Excitation, StateVariableFilter, MembershipSet, Identified, PlantStructure):

* any value outside its valid set is refused: by the core with a ConfigError, by the FMU at
  fmi2ExitInitializationMode (fmi2Fatal in pythonfmu 0.7.0) with a logged message naming the
  parameter;
* any valid set initialises (core: Controller(...) and a first step; FMU: initialisation and a
  first step with a finite u);
* the compiled kernel and the numpy path take the same step, over random configurations the
  kernel covers up to every bound (m, ref_order, VSC weights, rules), states and measurements
  (test_the_kernel_and_the_numpy_path_take_the_same_step, which ``make sanitize`` also runs).

RULES below is the table of every parameter's rule, one entry per model-description parameter
(test_every_parameter_of_the_model_description_has_a_rule fails when a parameter is added without
one). Values the core got wrong when these were written are kept out of the properties and pinned by
tests at the end (KNOWN), so that fixing them shows up.

FMU examples cost an instance each (3-60 ms), core examples about 1 ms: 60 FMU examples in all,
2,300 core ones (about 6 s together); the kernel property 30 examples, a few controller steps each
(about 25 s, most of it the numpy steps of 256-parameter networks). Generation is derandomised
(the same examples every run).
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import pytest
from fmpy.fmi1 import FMICallException
import numpy as np
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from fmu_src.core.config_file import default_config
from fmu_src.core.errors import ConfigError, ControllerError
from fmu_src.core.stack import Controller

from nfbc_testing.instances import FMI2_ERROR
from nfbc_testing.instances import instantiate as new_instance
from nfbc_testing.kernel_parity import STATE_ARRAYS, atol, perturbed, three_steps

INF, NAN = math.inf, math.nan
DEFAULT = default_config()
D = DEFAULT.parameters()
T0 = D["T"]
FMU_SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
CORE_SETTINGS = dict(deadline=None, derandomize=True,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# ---------------------------------------------------------------------------------------------
# strategies
# ---------------------------------------------------------------------------------------------
NONFINITE = st.sampled_from([NAN, INF, -INF])


def pos(lo=1e-6, hi=1e6):
    """Finite, > 0 (log-uniform-ish through hypothesis' float shrinking)."""
    return st.floats(min_value=lo, max_value=hi)


def nonpos():
    return st.one_of(st.just(0.0), st.just(-0.0), st.floats(max_value=0.0, allow_infinity=True,
                                                              allow_nan=False), NONFINITE)


def below(x):
    """Values < x, or NaN (what ``v >= x`` / ``v > x`` checks refuse)."""
    return st.one_of(st.floats(max_value=x, exclude_max=True, allow_infinity=True,
                               allow_nan=False), st.just(NAN))


def outside_unit():
    """Not in (0, 1]."""
    return st.one_of(nonpos(), st.floats(min_value=1.0, exclude_min=True, allow_infinity=True,
                                         allow_nan=False), st.just(NAN))


def finite(lo=-1e6, hi=1e6):
    return st.floats(min_value=lo, max_value=hi)


def text_not_in(valid):
    return (st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
                    max_size=12).filter(lambda s: s not in valid))


@dataclass(frozen=True)
class Rule:
    """``valid``: values valid with every other parameter at its default (None: none on its own,
    the parameter is drawn with others in :func:`valid_set`); ``invalid``: values that break the
    rule with the others at their defaults (None: none, or only KNOWN ones); ``names``: what the
    refusal must name (default: the parameter itself)."""

    valid: st.SearchStrategy | None
    invalid: st.SearchStrategy | None
    names: tuple[str, ...] = ()


def _hurwitz_invalid():
    # a non-positive coefficient makes s^5 + l1 s^4 + ... + l5 non-Hurwitz; non-finite too
    return nonpos()


RULES: dict[str, Rule] = {
    "config": Rule(st.sampled_from(["default", "paper", "flexible_joint.toml",
                                    "dc_motor_arm.toml"]),
                   text_not_in({"default", "paper", "flexible_joint.toml", "dc_motor_arm.toml",
                                "paper_physical.toml"})),
    "T": Rule(st.sampled_from([0.005, 0.01, 0.02, 0.025]), nonpos()),
    "identify": Rule(st.just(True), st.just(False), ("identify",)),   # needs commissioning_time 0
    "id_data": Rule(st.just("filter"), text_not_in({"filter", "observer"})),
    "lam": Rule(st.floats(min_value=0.0, max_value=1.0, exclude_min=True), outside_unit()),
    "track_lam": Rule(st.floats(min_value=0.0, max_value=1.0, exclude_min=True), outside_unit()),
    "P0": Rule(pos(), nonpos()),
    "track_P0": Rule(pos(), nonpos()),
    "change_P0": Rule(pos(), nonpos()),
    "p_min": Rule(st.floats(min_value=0.0, max_value=D["p_max"], exclude_max=True),
                  st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                            st.floats(min_value=D["p_max"]), NONFINITE)),
    "p_max": Rule(st.floats(min_value=D["p_min"], exclude_min=True, allow_infinity=True),
                  below(D["p_min"] + 1e-12).filter(lambda v: not v > D["p_min"])),
    "track_p_min": Rule(st.floats(min_value=0.0, max_value=D["track_p_max"], exclude_max=True),
                        st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                                  st.floats(min_value=D["track_p_max"]), NONFINITE)),
    "track_p_max": Rule(st.floats(min_value=D["track_p_min"], exclude_min=True,
                                  allow_infinity=True),
                        below(D["track_p_min"] + 1e-12).filter(lambda v: not v > D["track_p_min"])),
    "rls_normalize": Rule(st.booleans(), None),
    "svf_lambda": Rule(pos(1e-3, 1e4), nonpos()),
    "track_adapt": Rule(st.sampled_from(["all", "f", "constants", "constants+g", "none"]),
                        text_not_in({"all", "f", "constants", "constants+g", "none"})),
    "track_forgetting": Rule(st.sampled_from(["exponential", "directional"]),
                             text_not_in({"exponential", "directional"})),
    "change_threshold": Rule(st.floats(min_value=0.0, max_value=1e3),
                             st.one_of(st.floats(max_value=0.0, exclude_max=True,
                                                 allow_nan=False), NONFINITE)),
    "change_floor": Rule(pos(), nonpos()),
    "change_window": Rule(st.floats(min_value=T0, max_value=1e4), st.one_of(below(T0), NONFINITE)),
    "change_restart_time": Rule(st.floats(min_value=T0, max_value=D["change_holdoff"]),
                                st.one_of(below(T0), NONFINITE,
                                          st.floats(min_value=D["change_holdoff"],
                                                    exclude_min=True))),
    "change_holdoff": Rule(st.floats(min_value=D["change_restart_time"], max_value=1e4),
                           st.one_of(below(D["change_restart_time"]), NONFINITE)),
    "change_fallback": Rule(st.booleans(), None),
    "eta": Rule(st.floats(min_value=0.0, max_value=1.0, exclude_min=True), outside_unit()),
    **{f"L[{i}]": Rule(None, _hurwitz_invalid(), ("L=",)) for i in range(1, 6)},
    # the FMU's L has m + 1 = 5 gains: extended=False (4 gains) cannot be valid (KNOWN below)
    "extended": Rule(st.just(True), None),
    "observer_substeps": Rule(st.integers(1, 20), st.one_of(st.integers(-2**31, 0),
                                                            st.integers(1001, 2**31 - 1))),
    "observer_model_while_commissioning": Rule(st.booleans(), None),
    "as_printed": Rule(st.booleans(), None),
    **{f"{v}[{i}]": Rule(pos(1e-3, 1e4), nonpos())
       for v in ("c", "mu", "Gamma", "g_U") for i in range(1, 5)},
    **{f"sigma[{i}]": Rule(st.floats(min_value=0.0, max_value=1e3),
                           st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                                     NONFINITE)) for i in range(1, 5)},
    "K0": Rule(st.floats(min_value=D["K_min"], max_value=D["K_max"]),
               st.one_of(below(D["K_min"]), st.floats(min_value=D["K_max"], exclude_min=True,
                                                      allow_infinity=True), st.just(NAN))),
    "K_min": Rule(st.floats(max_value=D["K0"], allow_infinity=True, allow_nan=False),
                  st.one_of(st.floats(min_value=D["K0"], exclude_min=True, allow_infinity=True,
                                      allow_nan=False), st.just(NAN))),
    "K_max": Rule(st.floats(min_value=D["K0"], allow_infinity=True, allow_nan=False),
                  below(D["K0"])),
    "g_min": Rule(st.floats(min_value=0.0, max_value=1e6),
                  st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                            NONFINITE)),
    "derivative": Rule(st.sampled_from(["analytic", "difference", "command_filter"]),
                       text_not_in({"analytic", "difference", "command_filter"})),
    "cf_omega": Rule(pos(1e-3, 1e5), nonpos()),
    "cf_zeta": Rule(pos(1e-3, 1e2), nonpos()),
    # u_max = NaN is accepted today (KNOWN below); +inf means no limit
    "u_max": Rule(st.one_of(pos(1e-3, 1e6), st.just(INF)),
                  st.one_of(st.just(0.0), st.floats(max_value=0.0, allow_infinity=True,
                                                    allow_nan=False))),
    "max_missing": Rule(st.integers(0, 100_000), st.one_of(st.integers(-2**31, -1),
                                                           st.integers(100_001, 2**31 - 1))),
    "id_recover": Rule(st.integers(0, 100_000), st.one_of(st.integers(-2**31, -1),
                                                          st.integers(100_001, 2**31 - 1))),
    "stuck_time": Rule(pos(1e-3, 1e4), nonpos()),
    "stuck_motion": Rule(pos(1e-6, 1e3), nonpos()),
    "ref_source": Rule(st.sampled_from(["internal", "external"]),
                       text_not_in({"internal", "external"})),
    # every order up to the bound (16); beyond it refused (10^5 once tried to allocate 74 GiB)
    "ref_order": Rule(st.integers(1, 16), st.one_of(st.integers(-2**31, 0),
                                                    st.integers(17, 2**31 - 1))),
    "ref_pole": Rule(pos(1e-3, 1e3), nonpos()),
    "ref_gain": Rule(st.one_of(finite(1e-6, 1e6), finite(-1e6, -1e-6)),
                     st.one_of(st.just(0.0), NONFINITE)),
    "ref_amplitude": Rule(finite(), NONFINITE),
    "ref_period": Rule(pos(1e-2, 1e4), nonpos()),
    "commissioning_time": Rule(st.integers(200, 4000).map(lambda n: n * T0),   # >= settle_time
                               st.one_of(st.floats(max_value=0.0, exclude_max=True,
                                                   allow_nan=False),
                                         st.integers(0, 999).map(lambda n: (n + 0.5) * T0),
                                         st.just(NAN))),
    "settle_time": Rule(st.floats(min_value=0.0, max_value=D["commissioning_time"]),
                        st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                                  st.floats(min_value=D["commissioning_time"], exclude_min=True,
                                            allow_infinity=True), st.just(NAN))),
    "excitation_rms": Rule(st.floats(min_value=0.0, max_value=1e3),
                           st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_nan=False),
                                     NONFINITE)),
    "excitation_omega_min": Rule(st.floats(min_value=1e-3, max_value=D["excitation_omega_max"]),
                                 st.one_of(nonpos(), st.floats(min_value=D["excitation_omega_max"],
                                                               exclude_min=True)),
                                 ("excitation_omega",)),
    "excitation_omega_max": Rule(st.floats(min_value=D["excitation_omega_min"], max_value=1e4),
                                 st.one_of(below(D["excitation_omega_min"]), NONFINITE),
                                 ("excitation_omega",)),
    "excitation_n": Rule(st.integers(1, 40), st.one_of(st.integers(-2**31, 0),
                                                       st.integers(1001, 2**31 - 1))),
    "excitation_seed": Rule(st.integers(0, 2**31 - 1), st.integers(-2**31, -1)),
    "bias_amplitude": Rule(finite(), NONFINITE),
    "bias_period": Rule(pos(1e-2, 1e4), nonpos()),
    "excitation_taper": Rule(st.floats(min_value=0.0, max_value=1e3),
                             st.one_of(st.floats(max_value=0.0, exclude_max=True,
                                                 allow_nan=False), NONFINITE)),
    # adaptive commissioning (fmu_src/core/excitation.py), against the defaults of the others
    "commissioning": Rule(st.sampled_from(["fixed", "adaptive"]),
                          text_not_in({"fixed", "adaptive"})),
    "y_max": Rule(st.floats(min_value=D["probe_y"] * 1.01, max_value=1e3), nonpos()),
    "probe_y": Rule(st.floats(min_value=1e-3, max_value=D["y_max"] * 0.99),
                    st.one_of(nonpos(), st.floats(min_value=D["y_max"], allow_infinity=True,
                                                  allow_nan=False))),
    "probe_u0": Rule(st.floats(min_value=1e-4, max_value=D["probe_u_max"]), nonpos()),
    "probe_doubling": Rule(pos(1e-3, 1e3), nonpos()),
    "probe_u_max": Rule(st.floats(min_value=D["probe_u0"], max_value=1e6),
                        st.one_of(below(D["probe_u0"]), st.just(INF))),
    "probe_hold": Rule(st.floats(min_value=0.025, max_value=1e3),    # >= every T drawn
                       st.one_of(below(T0), st.just(INF))),
    "bias_angle": Rule(st.floats(min_value=0.0, max_value=1.5),
                       st.one_of(below(0.0), st.floats(min_value=math.pi / 2,
                                                       allow_infinity=True, allow_nan=False))),
    "excitation_rms_ratio": Rule(st.floats(min_value=0.0, max_value=1e3),
                                 st.one_of(below(0.0), st.just(INF))),
    "guard": Rule(st.floats(min_value=1e-3, max_value=1.0), outside_unit()),
    "guard_factor": Rule(st.floats(min_value=1e-3, max_value=1.0), outside_unit()),
    "guard_interval": Rule(st.floats(min_value=0.0, max_value=1e3),
                           st.one_of(below(0.0), st.just(INF))),
    "guard_lookahead": Rule(st.floats(min_value=0.0, max_value=1e3),
                            st.one_of(below(0.0), st.just(INF))),
    "guard_recover": Rule(st.floats(min_value=0.0, max_value=1e3),
                          st.one_of(below(0.0), st.just(INF))),
    # noise smoothing and bounded internals (fmu_src/core/noise.py, stack.py)
    "du_noise": Rule(st.one_of(pos(1e-3, 1e3), st.just(INF)),
                     st.one_of(st.floats(max_value=0.0, allow_infinity=True, allow_nan=False),
                               st.just(NAN))),
    "extrapolate_rules": Rule(st.booleans(), None),
    "x_bound": Rule(st.one_of(pos(1e-3, 1e6), st.just(INF)),
                    st.one_of(st.floats(max_value=0.0, allow_infinity=True, allow_nan=False),
                              st.just(NAN))),
    "u_bound": Rule(st.one_of(pos(1e-3, 1e6), st.just(INF)),
                    st.one_of(st.floats(max_value=0.0, allow_infinity=True, allow_nan=False),
                              st.just(NAN))),
    "f4.prior": Rule(finite(-1e8, 1e8), NONFINITE),
    **{f"f4.c[1,{j}]": Rule(finite(-1e3, 1e3), NONFINITE) for j in range(1, 6)},
    **{f"f4.a[1,{j}]": Rule(pos(1e-3, 1e3), nonpos()) for j in range(1, 6)},
    # bell exponents above ~3 can overflow t**b in a step (OverflowError, KNOWN below)
    **{f"f4.b[1,{j}]": Rule(pos(1e-3, 8.0), nonpos()) for j in range(1, 6)},
    "g4.prior": Rule(st.floats(min_value=D["g4.lower"], max_value=D["g4.upper"]),
                     st.one_of(below(D["g4.lower"]),
                               st.floats(min_value=D["g4.upper"], exclude_min=True,
                                         allow_infinity=True))),
    "g4.lower": Rule(st.floats(min_value=0.0, max_value=D["g4.prior"]),
                     st.one_of(st.floats(max_value=0.0, exclude_max=True, allow_infinity=True,
                                         allow_nan=False),
                               st.floats(min_value=D["g4.prior"], exclude_min=True,
                                         allow_infinity=True), st.just(NAN))),
    "g4.upper": Rule(st.floats(min_value=D["g4.prior"], allow_infinity=True, allow_nan=False),
                     below(D["g4.prior"])),
}


def hurwitz_gains():
    """L[1..5]: the coefficients of (s + r1)...(s + r5), roots r in [0.2, 20]."""
    def coefficients(roots):
        c = [1.0]
        for r in roots:
            c = [a + r * b for a, b in zip(c + [0.0], [0.0] + c)]
        return {f"L[{i}]": c[i] for i in range(1, 6)}
    return st.lists(st.floats(min_value=0.2, max_value=20.0), min_size=5,
                    max_size=5).map(coefficients)


@st.composite
def valid_set(draw) -> dict:
    """A consistent set of values for a random subset of the parameters (the rest default)."""
    out: dict = {}
    names = [n for n, r in RULES.items() if r.valid is not None and n != "config"]
    chosen = draw(st.lists(st.sampled_from(names), unique=True, max_size=len(names)))
    for name in chosen:
        out[name] = draw(RULES[name].valid)
    # cross-parameter rules, drawn together
    T = out.get("T", T0)
    if "T" in out or "commissioning_time" in out or "settle_time" in out or draw(st.booleans()):
        n_comm = draw(st.sampled_from([0, 50, 200, 1000]))
        out["commissioning_time"] = n_comm * T
        out["settle_time"] = draw(st.floats(0.0, out["commissioning_time"]))
        if n_comm == 0 and draw(st.booleans()):
            out["identify"] = False
    # the sample period against the observer's time constant and the backstepping gains
    # (T <= eta, c_i T < 1)
    if "eta" in out or "T" in out:
        out["eta"] = max(out.get("eta", D["eta"]), T)
    for i in range(1, 5):
        name = f"c[{i}]"
        if out.get(name, D[name]) * T >= 1.0:
            out[name] = draw(st.floats(1e-3, 0.99 / T))
    for lo, hi in (("p_min", "p_max"), ("track_p_min", "track_p_max")):
        if lo in out or hi in out:
            out[lo] = draw(st.floats(0.0, 1e3))
            out[hi] = out[lo] + draw(st.floats(1e-3, 1e6))
    if any(k.startswith("change_") for k in out) or "T" in out:
        out["change_window"] = draw(st.floats(T, 100.0))
        out["change_restart_time"] = draw(st.floats(T, 10.0))
        out["change_holdoff"] = out["change_restart_time"] + draw(st.floats(0.0, 10.0))
    if draw(st.booleans()):                       # id_data = 'observer' needs no change detection
        out["id_data"] = draw(st.sampled_from(["filter", "observer"]))
        if out["id_data"] == "observer":
            out["change_threshold"] = 0.0
    if draw(st.booleans()):                       # the observer gains, all five together
        if draw(st.booleans()):
            out.update(draw(hurwitz_gains()))
        else:                                     # the paper's escape hatch: any finite gains
            out.update({f"L[{i}]": draw(finite(-1e3, 1e3)) for i in range(1, 6)})
            out["as_printed"] = True
    if {"K0", "K_min", "K_max"} & set(out):
        a, b, c = sorted(draw(st.lists(finite(-1e3, 1e3), min_size=3, max_size=3)))
        out.update(K_min=a, K0=b, K_max=c)
    if {"y_max", "probe_y"} & set(out):
        ym = draw(st.floats(0.05, 100.0))
        out.update(y_max=ym, probe_y=draw(st.floats(0.001 * ym, 0.99 * ym)))
    if {"probe_u0", "probe_u_max"} & set(out):   # valid alone, but probe_u0 <= probe_u_max jointly
        u0 = draw(st.floats(1e-4, 1e3))
        out.update(probe_u0=u0, probe_u_max=u0 * draw(st.floats(1.0, 1e3)))
    if {"excitation_omega_min", "excitation_omega_max"} & set(out):
        lo = draw(st.floats(1e-2, 100.0))
        out.update(excitation_omega_min=lo, excitation_omega_max=lo + draw(st.floats(0.0, 100.0)))
    if {"g4.lower", "g4.upper", "g4.prior"} & set(out):
        # bounds around the default prior: the order-dependent refusal is KNOWN below
        lo = draw(st.floats(0.0, D["g4.prior"]))
        hi = draw(st.floats(D["g4.prior"], 1e7))
        assume(lo < hi)
        for key in ("g4.lower", "g4.upper", "g4.prior"):     # applied in this order
            out.pop(key, None)
        out.update({"g4.lower": lo, "g4.upper": hi,
                    "g4.prior": draw(st.floats(lo, hi))})
    return out


def invalid_value():
    """(name, value) with the value breaking the name's rule (the others at their defaults)."""
    names = sorted(n for n, r in RULES.items() if r.invalid is not None and n != "config")
    return st.sampled_from(names).flatmap(
        lambda n: st.tuples(st.just(n), RULES[n].invalid))


def named(message: str, name: str) -> bool:
    """Does the refusal name the parameter (or the group its rule is about)?"""
    return any(fragment in message for fragment in (RULES[name].names or (name,)))


# ---------------------------------------------------------------------------------------------
# coverage of the model description
# ---------------------------------------------------------------------------------------------
def test_every_parameter_of_the_model_description_has_a_rule(unpacked):
    _dir, md = unpacked["controller"]
    parameters = {v.name for v in md.modelVariables if v.causality == "parameter"}
    missing = sorted(parameters - set(RULES))
    assert not missing, f"add a rule to RULES for: {', '.join(missing)}"
    assert not sorted(set(RULES) - parameters), "RULES names parameters the FMU does not have"


# ---------------------------------------------------------------------------------------------
# the core (cheap: many examples)
# ---------------------------------------------------------------------------------------------
@settings(max_examples=1500, **CORE_SETTINGS)
@given(case=invalid_value())
def test_core_refuses_every_invalid_value_naming_the_parameter(case):
    name, value = case
    with pytest.raises(ConfigError) as info:
        Controller(DEFAULT.with_parameters({name: value}))
    assert named(str(info.value), name), (name, value, str(info.value))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")   # eta ~ 1e-300: gains overflow to inf
@settings(max_examples=800, **CORE_SETTINGS)
@given(values=valid_set())
def test_core_initialises_every_valid_set(values):
    """Every valid set initialises and its first step gives a finite u: no exception at all (a
    ControllerError here would be a valid configuration the controller cannot start with)."""
    ctrl = Controller(DEFAULT.with_parameters(values))
    state = ctrl.initial_state()
    u = ctrl.step(state, 0.0, 0.0)
    assert math.isfinite(u) and state.k == 1


def test_every_integer_parameter_has_its_range_in_the_model_description(unpacked):
    from fmu_src.core.limits import BOUNDS

    _dir, md = unpacked["controller"]
    ints = [v for v in md.modelVariables if v.causality == "parameter" and v.type == "Integer"]
    assert ints
    for v in ints:
        b = BOUNDS[v.name]
        assert (v.min, v.max) == (str(b.lo), str(b.hi)), v.name


# ---------------------------------------------------------------------------------------------
# the compiled kernel against the numpy path, up to every bound
# ---------------------------------------------------------------------------------------------
KERNEL_SETTINGS = dict(max_examples=30, deadline=None, derandomize=True,
                       suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _up_to(lo: int, hi: int):
    """Integers in [lo, hi], the bound itself drawn often."""
    return st.one_of(st.just(hi), st.integers(lo, hi))


@st.composite
def _network(draw, m: int, max_params: int):
    """The identified f_m: order 0 or 1 (consequents on up to all m states), up to 256 rules
    (grid or paired premises on up to 4 states), at most ``max_params`` parameters."""
    from fmu_src.core.anfis import AnfisSpec, MembershipSet

    order = draw(st.sampled_from([0, 1]))
    cons = ()
    if order == 1:
        cons = tuple(sorted(draw(st.permutations(range(1, m + 1)))[:draw(_up_to(0, m))]))
    max_rules = min(256, max_params // (len(cons) + 1))
    rules = draw(_up_to(1, max_rules))
    n_premises = draw(st.integers(0 if rules == 1 else 1, min(m, 4)))
    mode = draw(st.sampled_from(["grid", "paired"])) if n_premises else "grid"
    if mode == "paired":
        sizes = [min(rules, 256 // n_premises)] * n_premises
    elif n_premises == 1:
        sizes = [rules]
    else:
        sizes = draw(st.lists(st.integers(1, 16), min_size=n_premises, max_size=n_premises))
        while math.prod(sizes) > max_rules:
            sizes[sizes.index(max(sizes))] -= 1
    signals = draw(st.lists(st.integers(1, m), min_size=n_premises, max_size=n_premises))
    premises = tuple(
        MembershipSet(sig, tuple(float(c) for c in np.linspace(-2.0, 2.0, n)),
                      (draw(st.floats(0.3, 3.0)),) * n,
                      (draw(st.sampled_from([1.0, 1.5, 2.0, 3.0])),) * n)
        for sig, n in zip(signals, sizes))
    return AnfisSpec(premises=premises, rules=mode, consequent_signals=cons, order=order,
                     output_scale=draw(st.sampled_from([1.0, 10.0, 100.0])))


@st.composite
def kernel_case(draw):
    """A valid configuration the kernel covers (a known chain, the last equation identified),
    drawn up to every bound: m <= 15, ref_order <= 16, VSC weights <= 16, rules <= 256,
    parameters <= 64 (the one-call step) or <= 256 (the observer, identified system and f_hat in
    the kernel, the rest numpy); a number of samples to run first and the measurements."""
    from math import comb

    from fmu_src.core.anfis import AnfisSpec
    from fmu_src.core.configs import ControllerConfig
    from fmu_src.core.structure import Identified, Known, PlantStructure

    m = draw(_up_to(2, 15))
    g_identified = draw(st.booleans())
    budget = draw(st.sampled_from([64, 256])) - int(g_identified)
    f = Identified(draw(_network(m, budget)))
    g = (Identified(AnfisSpec(order=0, output_scale=10.0), prior=10.0, lower=1.0, upper=100.0)
         if g_identified else Known(draw(st.floats(1.0, 50.0))))
    structure = PlantStructure(
        m=m, f=tuple(Known(draw(st.floats(-0.5, 0.5))) for _ in range(m - 1)) + (f,),
        g=tuple(Known(draw(st.floats(0.5, 2.0))) for _ in range(m - 1)) + (g,))
    n_w, ref_order, n = draw(_up_to(1, 16)), draw(_up_to(1, 16)), m + 1
    # a short run for the large networks: their numpy steps (P up to 256 x 256) take the time
    pole = draw(st.floats(0.5, 3.0))
    n_comm = draw(st.integers(5, 30) if budget <= 64 else st.integers(3, 5))
    cfg = ControllerConfig(
        name="kernel-property", structure=structure,
        # the high-gain observer scales its gains by eta^-m: kept within 1e6
        eta=draw(st.floats(max(0.01, 10 ** (-6 / m)), 1.0)),
        L=tuple(float(comb(n, k)) for k in range(1, n + 1)),
        c=(2.0,) * m, mu=(5.0,) * m, Gamma=(1.0,) * m, sigma=(0.1,) * m, g_U=(1.0,) * m,
        vsc_steps=(m,), vsc_weights=tuple(draw(st.floats(0.0, 2.0)) for _ in range(n_w)),
        ref_order=ref_order, ref_pole=pole, ref_gain=pole ** ref_order, ref_amplitude=0.5,
        ref_period=draw(st.sampled_from([0.2, 0.5, 2.0])),
        commissioning_time=n_comm * 0.01, settle_time=draw(st.integers(0, n_comm)) * 0.01,
        track_adapt=draw(st.sampled_from(["all", "f", "constants", "constants+g", "none"])),
        track_forgetting=draw(st.sampled_from(["exponential", "directional"])),
        rls_normalize=draw(st.booleans()), change_threshold=draw(st.sampled_from([0.0, 3.0])),
        observer_substeps=draw(st.integers(1, 6)), g_min=0.5, K_max=50.0, excitation_rms=0.1,
        K0=draw(st.floats(0.0, 5.0)),         # the VSC term acts from the first sample
        P0=draw(st.sampled_from([1.0, 1e2, 1e4])), p_max=1e4)
    # the compared samples: one while commissioning, one while tracking (the first samples of
    # each phase are the numpy path's in both)
    compare = (draw(st.integers(1, n_comm - 1)),
               draw(st.integers(n_comm + 1, n_comm + (15 if budget <= 64 else 2))))
    steps = compare[1]
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    k = np.arange(steps + 1)
    ys = (draw(st.floats(0.01, 1.0)) * np.sin(draw(st.floats(0.5, 20.0)) * 0.01 * k
                                             + draw(st.floats(0.0, 6.3)))
          + draw(st.floats(0.0, 1e-3)) * rng.standard_normal(steps + 1))
    return cfg, [float(y) for y in ys], compare


@pytest.mark.skipif(__import__("fmu_src.core.kernel", fromlist=["load"]).load() is None,
                    reason="no C compiler: only the numpy path runs")
@settings(**KERNEL_SETTINGS)
@given(case=kernel_case())
def test_the_kernel_and_the_numpy_path_take_the_same_step(case):
    """From the same state (reached by running the configuration on random measurements, one
    sample compared while commissioning and one while tracking), the controller with its
    compiled kernel and the numpy path take the same step: u, and every array of the state, or
    both fail alike.

    The bound. Both compute the same real numbers; they differ by the rounding of sums taken in
    another order (numpy's BLAS, LAPACK's eigensolver against the kernel's left-to-right loops
    and QL), each a few eps relative to the magnitudes summed. So the difference is bounded by
    the effect of perturbing what the step starts from by a few eps: measured here by a third
    step, of the numpy path from the state and y changed by 4 eps relative entry by entry, and
    allowed 16 times that effect, plus 1e-12 of u (of 1 below 1) and of each array's largest
    entry. In a well-conditioned step this is 1e-12 relative; where the step amplifies rounding
    (high-gain observers of order 15, an a-priori error phi.theta - y that cancels many digits)
    it grows with it. States whose estimate diverged (|theta| > 1e8) are not compared."""
    cfg, ys, compare = case
    fast, ref = Controller(cfg), Controller(cfg, use_kernel=False)
    assert fast.kernel is not None and ref.kernel is None
    state = fast.initial_state()
    compared = 0
    for k, y in enumerate(ys):
        if k in compare and np.nanmax(np.abs(state.theta[0])) <= 1e8:
            _same_step(fast, ref, state, y)
            compared += 1
        try:
            fast.step(state, y)
        except ControllerError:
            break                        # the configuration failed: no later sample to compare
    assume(compared > 0)


def _same_step(fast, ref, state, y):
    """One sample from copies of ``state``: the kernel's step against the numpy path's."""
    cfg, m, net = fast.config, fast.m, fast.models[0]
    event(f"{'one-call step' if fast.fast is not None else 'kernel observer and model'}, "
          f"{'tracking' if state.k > fast.n_comm else 'commissioning'}")
    for name, value, bound in (("m", m, 15), ("ref_order", cfg.ref_order, 16),
                               ("VSC weights", fast.n_w, 16),
                               ("rules", net.f_net.n_rules, 256)):
        if value == bound:
            event(f"{name} at its bound")
    # the numpy step from the state and y changed by 4 eps relative, entry by entry (random
    # signs): how far rounding-sized differences in what the step starts from carry
    rng = np.random.default_rng(state.k)
    states, us = three_steps(fast, ref, state, y, perturbed(state, rng))
    uf, ur, ud = us
    if any(isinstance(u, ControllerError) for u in us[:2]):
        assert type(uf) is type(ur), (uf, ur)
        return
    sf, sr, sd = states
    probed = not isinstance(ud, ControllerError)
    bound = 1e-12 * max(1.0, abs(ur)) + (16 * abs(ud - ur) if probed else 0.0)
    assert abs(uf - ur) <= bound, (uf, ur, bound)
    for name in STATE_ARRAYS:
        a, b, c = (getattr(x, name) for x in (sf, sr, sd))
        a, b, c = (a[0], b[0], c[0]) if name in ("theta", "P") else (a, b, c)
        finite = np.isfinite(b)
        assert np.array_equal(np.isnan(a), np.isnan(b)), name
        if not finite.any():
            continue
        tol = atol(b, c, finite, probed)
        assert np.max(np.abs(a[finite] - b[finite])) <= tol, (name, a, b, tol)
    assert (sf.k, sf.phase, sf.id_quiet) == (sr.k, sr.phase, sr.id_quiet)


# ---------------------------------------------------------------------------------------------
# the FMU (expensive: few examples)
# ---------------------------------------------------------------------------------------------
def _set_all(inst, values):
    for name, value in values.items():
        inst.set_value(name, value)


@settings(max_examples=30, **FMU_SETTINGS)
@given(case=st.one_of(invalid_value(),
                      st.tuples(st.just("config"), RULES["config"].invalid)))
def test_fmu_refuses_every_invalid_value_at_initialization(unpacked, case):
    name, value = case
    inst = new_instance(*unpacked["controller"], "invalid", min_status=FMI2_ERROR)
    try:
        inst.call("setupExperiment", None, 0.0)
        inst.call("enterInitializationMode")
        inst.set_value(name, value)
        with pytest.raises(FMICallException) as info:
            inst.call("exitInitializationMode")
        assert info.value.status == FMI2_ERROR
        message = inst.messages()
        assert "fmi2ExitInitializationMode failed" in message, message
        assert named(message, name) or (name == "config" and "config=" in message), \
            (name, value, message)
    finally:
        inst.free()


@settings(max_examples=30, **FMU_SETTINGS)
@given(values=valid_set())
def test_fmu_initialises_every_valid_set_and_steps(unpacked, values):
    inst = new_instance(*unpacked["controller"], "valid", min_status=FMI2_ERROR)
    try:
        inst.initialize(start_time=0.0, values=values)
        T = values.get("T", T0)
        inst.set(y=0.0, y_ref=0.0)
        try:
            inst.call("doStep", 0.0, T)
        except FMICallException as exc:     # a runtime refusal is a discard, never worse
            assert exc.status == 2, inst.messages()
        assert math.isfinite(inst.get("u")[0])
        inst.call("terminate")
    finally:
        inst.free()


def test_fmu_accepts_each_shipped_base_configuration(instantiate):
    for base in ("default", "paper", "flexible_joint.toml", "dc_motor_arm.toml"):
        inst = instantiate("controller", name=f"base_{base}")
        inst.initialize(values={"config": base})
        assert inst.get("u") == [0.0]


# ---------------------------------------------------------------------------------------------
# KNOWN: defects the properties found in the core, now fixed; pinned as regression tests
# ---------------------------------------------------------------------------------------------
def _refused_naming(values: dict, name: str) -> bool:
    try:
        Controller(DEFAULT.with_parameters(values))
    except ConfigError as exc:
        return name in str(exc)
    except Exception:
        return False
    return False


def test_known_nan_output_limit_is_refused():
    assert _refused_naming({"u_max": NAN}, "u_max")


def test_known_negative_excitation_seed_is_refused_by_name():
    assert _refused_naming({"excitation_seed": -1}, "excitation_seed")


@pytest.mark.parametrize("order", list(itertools.permutations(("g4.lower", "g4.upper",
                                                                "g4.prior"))))
def test_known_consistent_g4_bounds_are_accepted_in_any_order(order):
    """Bounds and prior moved together out of the default's range (lower above the default upper
    bound): accepted whatever order the host sets them in, and all three applied."""
    wanted = {"g4.lower": 2e5, "g4.upper": 3e5, "g4.prior": 2.5e5}
    cfg = DEFAULT.with_parameters({name: wanted[name] for name in order})
    g4 = cfg.structure.g[3]
    assert (g4.lower, g4.upper, g4.prior) == (2e5, 3e5, 2.5e5)
    assert Controller(cfg).models[0].theta0[-1] * g4.anfis.output_scale == 2.5e5


def test_known_extended_false_is_refused_by_name():
    assert _refused_naming({"extended": False}, "extended")


def test_known_infinite_commissioning_time_is_refused_by_name():
    assert _refused_naming({"commissioning_time": INF}, "commissioning_time")


@pytest.mark.parametrize("use_kernel", [True, False])
def test_known_large_bell_exponent_fails_as_a_controller_error(use_kernel):
    """b = 256 once overflowed t**b (OverflowError). Now the memberships are crisp: inside the
    premise range the controller steps (finite u); outside it every membership underflows to 0
    and the step fails as a ControllerError saying so, the state untouched."""
    values = {**{f"f4.b[1,{j}]": 256.0 for j in range(1, 6)},
              "commissioning_time": 0.0, "settle_time": 0.0}
    ctrl = Controller(DEFAULT.with_parameters(values), use_kernel=use_kernel)
    state = ctrl.initial_state()
    us = [ctrl.step(state, y) for y in (0.0, 0.01, 0.02, 0.5, -0.9)]   # within +-1.5 rad
    assert all(math.isfinite(u) for u in us) and state.k == 5
    before = state.to_bytes()
    with pytest.raises(ControllerError, match="firing strengths vanish"):
        ctrl.step(state, 5.0)                   # 3.5 rad beyond the outermost centre (1.5)
    assert state.to_bytes() == before


def test_known_cases_are_kept_out_of_the_properties():
    """The strategies above exclude exactly the KNOWN values (so the properties stay green)."""
    assert RULES["extended"].invalid is None
    with pytest.raises(ConfigError):                   # the rest of u_max's rule holds
        Controller(DEFAULT.with_parameters({"u_max": 0.0}))
