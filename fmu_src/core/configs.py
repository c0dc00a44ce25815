"""Controller configuration: one frozen, validated object, and the two shipped configurations.

``paper_config()``
    Section 5 exactly as printed: physical coordinates, ``f2, g2, f4, g4`` identified by ANFIS on all
    four states from the observer's estimates, J = 2 rules, P0 = 1e6 I, Theta0 = 0, eta = 0.1,
    L = [10 10 20 20] (not Hurwitz: accepted behind ``as_printed``), c_i = 15, Gamma = 1,
    sigma = 0.1, g_U = 1, mu = 0.1, VSC at every step with the printed weight vector, initial values
    0.01. It does not work (docs/paper-reproduction.md).
``default_config()``
    What users get: the same class (1), ANFIS, RLS, observer (12) and backstepping with smooth VSC,
    applied to the normal-form realisation of the plant, with filter-based identification, a
    commissioning phase and an extended observer state. Every deviation is listed in docs/design.md.

Flat parameters (the FMU's variables) are produced by :meth:`ControllerConfig.parameters` and read
back by :meth:`ControllerConfig.with_parameters`, both through the one codec of
:mod:`fmu_src.core.parameters`.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

from .anfis import AnfisSpec, MembershipSet
from .errors import check
from .limits import check_count, check_size
from .parameters import VECTORS, decode, encode
from .rls import FORGETTING
from .structure import Identified, Known, PlantStructure

__all__ = ["ControllerConfig", "PerSample", "paper_config", "flexible_joint_physical",
           "INTEGER_PARAMETERS", "T_REF"]

# the integer parameters (FMU Integer variables), each bounded by limits.BOUNDS[name]
INTEGER_PARAMETERS = ("observer_substeps", "max_missing", "id_recover", "ref_order", "excitation_n",
                      "excitation_seed")

# The sample period the per-sample design parameters are given for: forgetting factors (lam,
# track_lam), RLS covariance levels (P0, p_min, p_max, track_*, change_P0), sample counts
# (max_missing, id_recover) and the observer's RK4 sub-steps. At another period T they are
# re-discretised so that the continuous-time design is the same (ControllerConfig.per_sample).
T_REF = 0.01


@dataclass(frozen=True)
class PerSample:
    """The per-sample values of the design parameters given for ``T_REF``, at the period ``T``.

    Forgetting ``lam^(T / T_REF)`` (the same memory in seconds); covariance levels times
    ``T / T_REF`` (P is the gain per sample: information accumulates ``T_REF / T`` times faster
    per second, so the same adaptation rate per second needs a proportionally smaller P; the
    bounds on its eigenvalues follow); sample counts times ``T_REF / T``, rounded up (the same time);
    observer sub-steps ``observer_substeps`` per ``T_REF``, at least one per sample (RK4 steps of
    at most ``T_REF / observer_substeps``). At ``T = T_REF`` every value is the parameter itself.
    """

    lam: float
    track_lam: float
    P0: float
    p_min: float
    p_max: float
    track_P0: float
    track_p_min: float
    track_p_max: float
    change_P0: float
    max_missing: int
    id_recover: int
    observer_substeps: int


@dataclass(frozen=True)
class ControllerConfig:
    """Every design parameter of the controller stack (see the module docstring)."""

    name: str
    structure: PlantStructure
    T: float = 0.01                      # sample period [s]
    # identifier (Section 2)
    identify: bool = True
    id_data: str = "filter"              # "filter" | "observer"
    lam: float = 0.995                   # RLS forgetting factor during commissioning
    P0: float = 1.0e4
    p_min: float = 0.01
    p_max: float = 1.0e4
    rls_normalize: bool = True           # normalised RLS (divide by sqrt(1 + |phi|^2))
    svf_lambda: float = 40.0             # state-variable filter pole [rad/s]
    track_adapt: str = "constants"       # adapting while tracking: "all", "f" (f consequents),
    #                                      "constants" (f rule constants), "constants+g", "none"
    track_lam: float = 0.995
    track_P0: float = 1.0
    track_p_min: float = 0.01
    track_p_max: float = 10.0
    track_forgetting: str = "exponential"  # "exponential" | "directional" (rls.py)
    # change detection and estimator restart while tracking (filter data; identifier.py)
    change_threshold: float = 0.0        # |e| > threshold RMS(e) + floor: a change (0: off;
    #                                      inactive without identification or tracking adaptation)
    change_floor: float = 0.03           # absolute part of the bound (normalised error)
    change_window: float = 1.0           # time constant of the running RMS [s]
    change_holdoff: float = 1.0          # no new detection this long after one [s]
    change_restart_time: float = 1.0     # restart with filter-transient terms this long [s]
    change_P0: float = 1.0e3             # initial covariance of a restart (and transient terms)
    change_fallback: bool = True         # restart from the estimate at the start of tracking
    extrapolate_rules: bool = False      # at the start of tracking, rules the commissioning did
    #                                      not inform take their neighbours' consequents
    # observer (12)
    eta: float = 0.01
    L: tuple[float, ...] = (5.0, 10.0, 10.0, 5.0, 1.0)
    extended: bool = True
    observer_substeps: int = 4
    observer_model_while_commissioning: bool = True    # identified model in (12) before tracking
    as_printed: bool = False
    x0: float | None = None              # initial estimate of every state; None: x_hat_1 = y_0, rest 0
    # backstepping (13)-(15)
    c: tuple[float, ...] = (20.0, 20.0, 20.0, 20.0)
    mu: tuple[float, ...] = (60.0, 60.0, 60.0, 60.0)
    Gamma: tuple[float, ...] = (10.0, 10.0, 10.0, 10.0)
    sigma: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1)
    g_U: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    vsc_steps: tuple[int, ...] = (4,)
    vsc_weights: str | tuple[float, ...] = (1.0, 1.0, 1.0)
    K0: float = 0.0
    K_min: float = 0.0
    K_max: float = 300.0
    g_min: float = 500.0
    derivative: str = "analytic"         # "analytic" | "difference" | "command_filter"
    cf_omega: float = 200.0
    cf_zeta: float = 1.0
    u_max: float = math.inf              # output limit [N.m]; K_hat holds while u saturates
    x_bound: float = 20.0                # |x_hat_1| beyond it (and |x_hat_i| beyond it (2/eta)^(i-1),
    #                                      sigma_hat likewise): the estimates ran away, an error
    u_bound: float = 1.0e6               # |u| beyond it: the control ran away, an error
    # sensor faults: NaN is a missing sample (held, flagged), +-Inf an invalid one (refused)
    max_missing: int = 50                # consecutive missing samples bridged on the model (0: none)
    stuck_time: float = 0.05             # y frozen this long while y_d moves: sensor flagged stuck [s]
    stuck_motion: float = 0.01           # y_d change that makes a frozen y implausible [rad]
    #                                      (6 counts of a 4096-count encoder: no false alarm)
    id_recover: int = 20                 # samples without identification after a sensor fault
    # reference (Section 5)
    ref_source: str = "internal"         # "internal" square wave | "external" y_ref
    ref_order: int = 3
    ref_pole: float = 2.0
    ref_gain: float = 1.0
    ref_amplitude: float = 10.0
    ref_period: float = 20.0
    # commissioning (not in the paper)
    commissioning_time: float = 10.0     # excitation, then a quiet settle before tracking
    settle_time: float = 2.0
    excitation_rms: float = 0.3
    excitation_omega_min: float = 1.1
    excitation_omega_max: float = 25.7
    excitation_n: int = 8
    excitation_seed: int = 1
    bias_amplitude: float = 0.8
    bias_period: float = 8.0
    excitation_taper: float = 0.5
    # adaptive commissioning (excitation.AdaptiveExcitation): a gain probe, then an excitation
    # scaled from the measured static gain; "fixed" uses the amplitudes above as they are (so
    # does "adaptive" with less than 4 s of excitation, commissioning_time - settle_time)
    commissioning: str = "fixed"         # "fixed" | "adaptive"
    y_max: float = 1.6                   # |y| bound of commissioning [rad] (beyond: an error)
    probe_y: float = 0.3                 # output motion that ends the gain probe [rad]
    probe_u0: float = 0.05               # first probe torque [N.m]
    probe_doubling: float = 0.25         # the probe torque doubles every ... [s]
    probe_u_max: float = 20.0            # largest probe torque [N.m]
    probe_hold: float = 0.4              # torque held this long to measure the gain [s]
    bias_angle: float = 1.0              # static deflection of the bias sine's peak [rad]
    excitation_rms_ratio: float = 0.2    # multisine RMS per N.m of measured gain
    guard: float = 0.8                   # |y| > guard y_max scales the excitation down ...
    guard_factor: float = 0.6            # ... by this factor ...
    guard_interval: float = 0.2          # ... at most once per ... [s]
    guard_lookahead: float = 0.25        # the guard also tests y + lookahead y' [s]
    guard_recover: float = 0.0           # below the guard the scale recovers, time constant [s]
    # noise (noise.py): the RMS change of u per sample that measurement noise may cause; at the
    # start of tracking the first smoothing level (observer bandwidth, output filter) whose
    # prediction stays within it is taken (inf: none; needs adaptive commissioning)
    du_noise: float = math.inf

    def __post_init__(self):
        m = self.structure.m
        # counts first: nothing below may allocate by a count that is out of range
        for name in INTEGER_PARAMETERS:
            check_count(name, getattr(self, name))
        if not isinstance(self.vsc_weights, str):
            check_size("vsc_weights", len(self.vsc_weights), "vsc_weights")
        check(math.isfinite(self.T) and self.T > 0, "T", self.T, "sample period must be > 0")
        check(self.id_data in ("filter", "observer"), "id_data", self.id_data,
              "must be 'filter' or 'observer'")
        for name in ("lam", "track_lam"):
            v = getattr(self, name)
            check(math.isfinite(v) and 0.0 < v <= 1.0, name, v, "forgetting factor must be in (0, 1]")
        for name in ("P0", "track_P0"):
            v = getattr(self, name)
            check(math.isfinite(v) and v > 0, name, v, "initial covariance must be > 0")
        for lo, hi in (("p_min", "p_max"), ("track_p_min", "track_p_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            check(a >= 0 and math.isfinite(a), lo, a, "must be >= 0 and finite")
            check(b > a, hi, b, f"must exceed {lo}={a}")
        check(self.track_adapt in ("all", "f", "constants", "constants+g", "none"), "track_adapt",
              self.track_adapt, "must be 'all', 'f', 'constants', 'constants+g' or 'none'")
        check(self.track_forgetting in FORGETTING, "track_forgetting", self.track_forgetting,
              "must be 'exponential' or 'directional'")
        self._check_change_detection()
        check(self.ref_source in ("internal", "external"), "ref_source", self.ref_source,
              "must be 'internal' or 'external'")
        check(self.commissioning in ("fixed", "adaptive"), "commissioning", self.commissioning,
              "must be 'fixed' or 'adaptive'")
        check(self.du_noise > 0, "du_noise", self.du_noise, "must be > 0 [N.m] (inf: off)")
        check(self.u_max > 0, "u_max", self.u_max, "output limit must be > 0 (inf: none)")
        for name in ("x_bound", "u_bound"):
            v = getattr(self, name)
            check(v > 0 and not math.isnan(v), name, v, "must be > 0 (inf: no bound)")
        for name in ("commissioning_time", "settle_time"):
            check(math.isfinite(getattr(self, name)), name, getattr(self, name), "must be finite")
        check(math.isfinite(self.stuck_time) and self.stuck_time > 0, "stuck_time", self.stuck_time,
              "must be > 0")
        check(math.isfinite(self.stuck_motion) and self.stuck_motion > 0, "stuck_motion",
              self.stuck_motion, "must be > 0")
        n_comm = self.commissioning_time / self.T
        check(self.commissioning_time >= 0 and abs(n_comm - round(n_comm)) < 1e-9,
              "commissioning_time", self.commissioning_time,
              f"must be >= 0 and a whole number of samples (T={self.T})")
        check(math.isfinite(self.settle_time) and 0 <= self.settle_time <= self.commissioning_time,
              "settle_time", self.settle_time, "must lie in [0, commissioning_time]")
        if self.commissioning_time > 0:
            check(self.identify, "commissioning_time", self.commissioning_time,
                  "a commissioning phase needs the identifier (identify=True) -- or set it to 0")
        check(self.x0 is None or math.isfinite(self.x0), "x0", self.x0, "must be finite")
        for name in VECTORS:
            if name != "L":
                check(len(getattr(self, name)) == m, name, getattr(self, name),
                      f"needs one value per step (m={m})")
        self._check_sample_period()

    def _check_sample_period(self) -> None:
        """Periods the sampled design cannot work at (docs/design.md, "Sample period")."""
        if not (math.isfinite(self.eta) and self.eta > 0):
            return                                  # the observer refuses eta itself, by name
        check(self.T <= self.eta * (1.0 + 1e-9), "T", self.T,
              f"the sample period must not exceed the observer's time constant eta={self.eta} "
              f"(the high-gain observer (12) sampled slower than its poles at -1/eta: measured, "
              f"the loop diverges at T = 1.6 eta and 2 eta); use T <= {self.eta} or raise eta")
        c_max = max((c for c in self.c if math.isfinite(c)), default=0.0)
        check(c_max * self.T < 1.0, "T", self.T,
              f"c_i T must stay below 1 (c up to {c_max}: the backstepping gains sampled at T; "
              f"measured, c T = 1.0 diverges, 0.8 tracks); use T < {1.0 / c_max:g} s or lower c"
              if c_max > 0 else "")

    def _check_change_detection(self) -> None:
        check(math.isfinite(self.change_threshold) and self.change_threshold >= 0,
              "change_threshold", self.change_threshold, "must be >= 0 and finite (0: off)")
        check(math.isfinite(self.change_floor) and self.change_floor > 0, "change_floor",
              self.change_floor, "must be > 0 and finite")
        check(math.isfinite(self.change_window) and self.change_window >= self.T, "change_window",
              self.change_window, f"must be finite and >= the sample period T={self.T}")
        check(math.isfinite(self.change_restart_time) and self.change_restart_time >= self.T,
              "change_restart_time", self.change_restart_time,
              f"must be finite and >= the sample period T={self.T}")
        hold, restart = self.change_holdoff, self.change_restart_time
        check(math.isfinite(hold) and hold >= restart, "change_holdoff", hold,
              f"must be finite and >= change_restart_time={restart} "
              "(no new detection during a restart)")
        check(math.isfinite(self.change_P0) and self.change_P0 > 0, "change_P0", self.change_P0,
              "initial covariance must be > 0")
        if self.change_threshold > 0 and self.identify:
            check(self.id_data == "filter", "change_threshold", self.change_threshold,
                  "change detection works on filter data (id_data='filter') -- or set it to 0")

    # ---- flat parameters ---------------------------------------------------------------------
    @property
    def n_commissioning(self) -> int:
        return int(round(self.commissioning_time / self.T))

    @functools.cached_property
    def per_sample(self) -> PerSample:
        """The per-sample design parameters at this ``T`` (:class:`PerSample`)."""
        q = self.T / T_REF
        if q == 1.0:   # the parameters themselves: the same bits as before re-discretisation
            return PerSample(self.lam, self.track_lam, self.P0, self.p_min, self.p_max,
                             self.track_P0, self.track_p_min, self.track_p_max, self.change_P0,
                             self.max_missing, self.id_recover, self.observer_substeps)

        def count(n: int) -> int:
            return int(math.ceil(n / q - 1e-9))
        return PerSample(
            lam=self.lam ** q, track_lam=self.track_lam ** q, P0=self.P0 * q,
            p_min=self.p_min * q, p_max=self.p_max * q, track_P0=self.track_P0 * q,
            track_p_min=self.track_p_min * q, track_p_max=self.track_p_max * q,
            change_P0=self.change_P0 * q, max_missing=count(self.max_missing),
            id_recover=count(self.id_recover),
            observer_substeps=max(1, int(math.ceil(self.observer_substeps * q - 1e-9))))

    def parameters(self) -> dict:
        """Flat ``{name: value}`` of every scalar design parameter (FMU variable names; the codec
        :mod:`fmu_src.core.parameters`)."""
        return encode(self)

    @property
    def tunable(self) -> frozenset:
        """Parameters that are meaningful to change during a run (gains, limits, forgetting)."""
        names = set()
        for v in ("c", "mu", "Gamma", "sigma", "g_U"):
            names |= {f"{v}[{i}]" for i in range(1, self.structure.m + 1)}
        names |= {"K_max", "g_min", "u_max", "track_lam", "max_missing", "stuck_time", "stuck_motion"}
        return frozenset(names)

    def with_parameters(self, values: dict) -> "ControllerConfig":
        """A validated copy with flat parameters changed; unknown names are refused (the codec
        :mod:`fmu_src.core.parameters`)."""
        return decode(self, values)


# ---- the flexible-joint structures ------------------------------------------------------------
def flexible_joint_physical(rules: str = "paired", as_printed: bool = True) -> PlantStructure:
    """Physical coordinates of Section 5: ``f2, g2, f4, g4`` identified on all four states.

    Premise parameters as printed in Section 5 (two bell functions per input, b = 1); ``rules``
    chooses between the two readings of "J = 2 rules for each input". Theta0 = 0 as printed.
    """
    prem = (
        MembershipSet(1, (-1 / 3, 1 / 3), (1 / 3, 1 / 3), (1.0, 1.0)),
        MembershipSet(2, (-1 / 6, 1 / 6), (1 / 6, 1 / 6), (1.0, 1.0)),
        MembershipSet(3, (-10 / 3, 10 / 3), (10 / 3, 10 / 3), (1.0, 1.0)),
        MembershipSet(4, (-10 / 6, 10 / 6), (10 / 6, 10 / 6), (1.0, 1.0)),
    )
    net = AnfisSpec(premises=prem, rules=rules, consequent_signals=(1, 2, 3, 4), order=1)
    return PlantStructure(
        m=4,
        f=(Known(0.0), Identified(net), Known(0.0), Identified(net)),
        g=(Known(1.0), Identified(net), Known(1.0), Identified(net)),
        as_printed=as_printed,
        names=("theta_l", "theta_l'", "theta_m", "theta_m'"))


def paper_config(rules: str = "paired") -> ControllerConfig:
    """Section 5 exactly as printed (expected to fail; see docs/paper-reproduction.md)."""
    return ControllerConfig(
        name="paper", structure=flexible_joint_physical(rules), T=0.01,
        identify=True, id_data="observer", lam=0.995, P0=1.0e6, p_min=0.0, p_max=math.inf,
        track_adapt="all", track_lam=0.995, track_P0=1.0e6, track_p_min=0.0, track_p_max=math.inf,
        rls_normalize=False, eta=0.1, L=(10.0, 10.0, 20.0, 20.0), extended=False, observer_substeps=4, as_printed=True,
        x0=0.01,
        c=(15.0,) * 4, mu=(0.1,) * 4, Gamma=(1.0,) * 4, sigma=(0.1,) * 4, g_U=(1.0,) * 4,
        vsc_steps=(1, 2, 3, 4), vsc_weights="as_printed", K0=0.01, K_min=-math.inf, K_max=math.inf,
        g_min=0.0, derivative="difference", commissioning_time=0.0, settle_time=0.0)
