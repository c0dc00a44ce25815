"""The controller stack: one explicit state and one step function ``y_k -> u_k``.

Per sample ``k`` (time ``t_k = (k - n_commissioning) T``; tracking starts at ``t = 0``)::

    1. measure y_k
    2. advance the state-variable filters of y and u over [t_(k-1), t_k]   (filter identification)
    3. RLS update of the identified consequents (Section 2); while tracking on filter data, a
       test for an abrupt plant change first, and after one a restart of the estimator
    4. advance the observer (12) over [t_(k-1), t_k] with u_(k-1) held    (observer identification:
       RLS after this step, on x_hat and x_hat')
    5. reference y_d and its derivatives at t_k
    6. u_k: excitation while commissioning (t_k < 0), else backstepping (13)-(15); K_hat update
    7. hold u_k over [t_k, t_(k+1)]

Everything that evolves is in :class:`ControllerState`; :class:`Controller` holds only derived
constants of a validated :class:`~fmu_src.core.configs.ControllerConfig`. A state can be copied,
serialised to bytes and restored, which is what an FMU's get/set/serialize state and reset need.
"""
from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .backstepping import Backstepping, BacksteppingGains
from .configs import T_REF, ControllerConfig
from .errors import ConfigError, ControllerError, check
from .excitation import AdaptiveExcitation, Excitation
from .identifier import (ChangeDetector, EquationModel, chain_map, equation_models,
                         filter_transient_basis)
from .kernel import FastStep, KernelModel
from .noise import level_constants
from .kernel import load as load_kernel
from .observer import Observer
from .reference import Reference
from .rls import rls_update
from .svf import StateVariableFilter
from .structure import Known

__all__ = ["Controller", "ControllerState"]

PHASE_COMMISSIONING, PHASE_TRACKING = 0, 1
ADAPTIVE_MIN_TIME = 4.0   # [s] of excitation below which adaptive commissioning is the fixed one


@dataclass
class ControllerState:
    """Everything that evolves in the controller (explicit, copyable, serialisable).

    Attributes
    ----------
    k : int                 samples taken so far
    xe : ndarray (n,)       observer state x_hat (and sigma_hat when extended)
    theta : list of ndarray consequents Theta_i, one per identified equation
    P : list of ndarray     RLS covariances (of the adapting subset; during a restart after a
                            detected change also of the filter-transient terms)
    wy, wu : ndarray        state-variable filter states of y and u
    wr : ndarray            reference filter state
    K : ndarray (m, n_w)    adaptive VSC bounds K_hat_i
    mem : ndarray (m+1,)    previous virtual controls x_1d..x_md and u
    cf : ndarray (m, 2)     command-filter states
    y_prev, u : float       last measurement and the control being held
    phase : int             0 commissioning, 1 tracking
    diag : ndarray          last y_d, z, x_d, f_hat, g_hat (for outputs)
    xi : ndarray (m,)       state of the identified system (4) run in parallel from t = 0,
                            driven by u alone (its output y_i = xi_1 shows what the model learned)
    theta_ref : list        consequents at the start of tracking (restart point after a change)
    id_level : float        running mean square of the normalised prediction error (NaN: none yet)
    k_change : int          sample of the last detected plant change (-1: none)
    nu : ndarray (m+1,)     coefficients of the filter-transient terms during a restart
    nu_scale : float        regressor norm at the last detected change (scales those terms)
    missing : int           consecutive missing samples (NaN measurements) bridged so far
    frozen : int            consecutive samples with y exactly equal to the previous one
    freeze_yd : float       y_d when y froze (a frozen y while y_d moves: stuck sensor)
    sensor_ok : float       1 when the last sample was a plausible measurement, else 0
    id_quiet : int          samples left without identification after a sensor fault
    y_raw : float           the last measurement as received (a stuck sensor repeats it)
    comm : ndarray          adaptive commissioning state (excitation.AdaptiveExcitation, C_*)
    level : int             smoothing level while tracking (noise.LEVELS: observer bandwidth,
                            output filter), chosen from the noise measured while commissioning
    hist : ndarray (h, n+1) ring of [x_hat before the sample, u held into it] of the last h
                            repeated samples (a stuck sensor is undone back to its first one)
    """

    k: int
    xe: np.ndarray
    theta: list
    P: list
    wy: np.ndarray
    wu: np.ndarray
    wr: np.ndarray
    K: np.ndarray
    mem: np.ndarray
    cf: np.ndarray
    y_prev: float
    u: float
    phase: int
    diag: np.ndarray
    xi: np.ndarray
    theta_ref: list
    id_level: float
    k_change: int
    nu: np.ndarray
    nu_scale: float
    missing: int = 0
    frozen: int = 0
    freeze_yd: float = 0.0
    sensor_ok: float = 1.0
    id_quiet: int = 0
    y_raw: float = math.nan
    comm: np.ndarray = field(default_factory=AdaptiveExcitation.initial)
    hist: np.ndarray = field(default_factory=lambda: np.zeros((1, 1)))
    level: int = 0

    def copy(self) -> "ControllerState":
        return ControllerState(
            k=self.k, xe=self.xe.copy(), theta=[t.copy() for t in self.theta],
            P=[p.copy() for p in self.P], wy=self.wy.copy(), wu=self.wu.copy(), wr=self.wr.copy(),
            K=self.K.copy(), mem=self.mem.copy(), cf=self.cf.copy(), y_prev=self.y_prev, u=self.u,
            phase=self.phase, diag=self.diag.copy(), xi=self.xi.copy(),
            theta_ref=[t.copy() for t in self.theta_ref], id_level=self.id_level,
            k_change=self.k_change, nu=self.nu.copy(), nu_scale=self.nu_scale,
            missing=self.missing, frozen=self.frozen, freeze_yd=self.freeze_yd,
            sensor_ok=self.sensor_ok, id_quiet=self.id_quiet, y_raw=self.y_raw,
            comm=self.comm.copy(), hist=self.hist.copy(), level=self.level)

    def to_bytes(self) -> bytes:
        """Serialise (numpy ``.npz``, no pickle)."""
        arrays = {"k": np.array(self.k), "y_prev": np.array(self.y_prev), "u": np.array(self.u),
                  "phase": np.array(self.phase), "n_eq": np.array(len(self.theta)),
                  "id_level": np.array(self.id_level), "k_change": np.array(self.k_change),
                  "nu_scale": np.array(self.nu_scale),
                  "faults": np.array([self.missing, self.frozen, self.freeze_yd, self.sensor_ok,
                                      self.id_quiet, self.y_raw], dtype=float),
                  "level": np.array(self.level)}
        for name in ("xe", "wy", "wu", "wr", "K", "mem", "cf", "diag", "xi", "nu", "comm", "hist"):
            arrays[name] = getattr(self, name)
        for i, (t, p, r) in enumerate(zip(self.theta, self.P, self.theta_ref)):
            arrays[f"theta{i}"], arrays[f"P{i}"], arrays[f"theta_ref{i}"] = t, p, r
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> "ControllerState":
        try:
            z = np.load(io.BytesIO(data), allow_pickle=False)
            n = int(z["n_eq"])
            return cls(k=int(z["k"]), xe=z["xe"].copy(), theta=[z[f"theta{i}"].copy() for i in range(n)],
                       P=[z[f"P{i}"].copy() for i in range(n)], wy=z["wy"].copy(), wu=z["wu"].copy(),
                       wr=z["wr"].copy(), K=z["K"].copy(), mem=z["mem"].copy(), cf=z["cf"].copy(),
                       y_prev=float(z["y_prev"]), u=float(z["u"]), phase=int(z["phase"]),
                       diag=z["diag"].copy(), xi=z["xi"].copy(),
                       theta_ref=[z[f"theta_ref{i}"].copy() for i in range(n)],
                       id_level=float(z["id_level"]), k_change=int(z["k_change"]),
                       nu=z["nu"].copy(), nu_scale=float(z["nu_scale"]),
                       missing=int(z["faults"][0]), frozen=int(z["faults"][1]),
                       freeze_yd=float(z["faults"][2]), sensor_ok=float(z["faults"][3]),
                       id_quiet=int(z["faults"][4]), y_raw=float(z["faults"][5]),
                       comm=z["comm"].copy(), hist=z["hist"].copy(), level=int(z["level"]))
        except (ValueError, KeyError, OSError) as exc:
            raise ValueError(f"not a serialised controller state: {exc}") from None


class Controller:
    """Derived constants of a configuration, and the step function.

    Parameters
    ----------
    config : ControllerConfig
    model : callable, optional
        ``model(x_hat, u) -> x_hat'`` replacing the identified model in the observer and
        ``(f_m, g_m)`` in the control law (exact-model baseline); signature
        ``model(x) -> (F_without_u, g_m)`` with ``F_without_u`` shape (m,). Default: identified.
    use_kernel : bool, optional
        Use the compiled kernel (:mod:`.kernel`) for the observer and the identified system when
        the structure allows it and it is available (default); False forces the numpy path.
    """

    def __init__(self, config: ControllerConfig, model=None, use_kernel: bool = True):
        self.config = cfg = config
        s = cfg.structure
        self.m = m = s.m
        self.models: list[EquationModel] = equation_models(s)
        self.model_by_eq = {mdl.i: mdl for mdl in self.models}
        self.exact = model
        # observer and the Jacobian of H_hat
        jac = None
        if s.is_known_chain():
            C = chain_map(s)
            jac = np.linalg.inv(C[:m, :m])
        ps = self.per_sample = cfg.per_sample        # the design re-discretised for cfg.T
        self.observer = Observer(m, cfg.eta, cfg.L, cfg.extended, ps.observer_substeps, jac,
                                 as_printed=cfg.as_printed)
        # sigma_hat enters x_hat' through J^(-1) B: its effect on the last equation
        self.sigma_gain = 0.0
        if cfg.extended:
            check(jac is not None, "extended", True,
                  "the extended observer state needs a known chain (constant Jacobian of H_hat)")
            self.sigma_gain = float(np.linalg.inv(jac)[m - 1, m - 1])
        gains = BacksteppingGains(
            c=cfg.c, mu=cfg.mu, Gamma=cfg.Gamma, sigma=cfg.sigma, g_U=cfg.g_U,
            vsc_steps=cfg.vsc_steps, vsc_weights=cfg.vsc_weights, K0=cfg.K0, K_min=cfg.K_min,
            K_max=cfg.K_max, g_min=cfg.g_min, derivative=cfg.derivative, cf_omega=cfg.cf_omega,
            cf_zeta=cfg.cf_zeta)
        self.backstepping = Backstepping(s, gains, cfg.T, self.model_by_eq)
        self.n_w = gains.n_weights
        # identification data
        self.C = None
        if cfg.identify and cfg.id_data == "filter":
            self.C = chain_map(s)
            ids = s.identified()
            check(all(i == m for _, i in ids), "id_data", "filter",
                  f"identifies equation m={m} only; identified functions are {ids}")
            self.svf_y = StateVariableFilter(m + 1, cfg.svf_lambda, cfg.T, "foh")
            self.svf_u = StateVariableFilter(m + 1, cfg.svf_lambda, cfg.T, "zoh")
        self.reference = Reference(cfg.ref_order, cfg.ref_pole, cfg.ref_gain, cfg.ref_amplitude,
                                   cfg.ref_period, cfg.T, m)
        self.n_comm = cfg.n_commissioning
        self.n_excite = int(round((cfg.commissioning_time - cfg.settle_time) / cfg.T))
        self.excitation = Excitation(cfg.commissioning_time - cfg.settle_time, cfg.excitation_rms,
                                     cfg.excitation_omega_min, cfg.excitation_omega_max,
                                     cfg.excitation_n, cfg.excitation_seed, cfg.bias_amplitude,
                                     cfg.bias_period, cfg.excitation_taper)
        self.adaptive = None
        if cfg.commissioning == "adaptive":
            self.adaptive = AdaptiveExcitation(
                cfg.T, self.n_excite, cfg.y_max, cfg.probe_y, cfg.probe_u0, cfg.probe_doubling,
                cfg.probe_u_max, cfg.probe_hold, cfg.bias_angle, cfg.excitation_rms_ratio,
                cfg.excitation_omega_min, cfg.excitation_omega_max, cfg.excitation_n,
                cfg.excitation_seed, cfg.excitation_taper, cfg.guard, cfg.guard_factor,
                cfg.guard_interval, cfg.guard_lookahead, cfg.guard_recover, self.excitation)
            # the gain probe and its hold take 1-2 s: a shorter excitation keeps the fixed one
            # (the parameters are checked all the same)
            if self.n_comm == 0 or self.n_excite * cfg.T < ADAPTIVE_MIN_TIME:
                self.adaptive = None
        self.active = []
        for mdl in self.models:
            if cfg.track_adapt == "constants":
                self.active.append(mdl.rule_constants())
            elif cfg.track_adapt == "constants+g":
                self.active.append(mdl.rule_constants(include_g=True))
            elif cfg.track_adapt == "f":
                self.active.append(np.arange(mdl.nf))
            else:
                self.active.append(None)
        self.theta_prior = [mdl.theta0.copy() for mdl in self.models]
        self.kernel = None
        lib = load_kernel() if use_kernel and model is None else None
        if lib is not None and KernelModel.applies(lib, s, self.models):
            self.kernel = KernelModel(lib, s, self.models[0], self.observer.gain,
                                      self.observer.jac_inv)
        self._change_detection_setup()
        # repeated samples remembered (to undo a stuck sensor's samples before it was flagged)
        self.n_hist = int(math.ceil(cfg.stuck_time / cfg.T - 1e-9)) + 2
        # smoothing levels (noise.py): observer bandwidth and output filter, chosen at the start
        # of tracking from the noise measured while commissioning; level 0 is the design itself
        self.levels = [(cfg.eta, 0.0, math.nan)]
        if (math.isfinite(cfg.du_noise) and self.adaptive is not None and cfg.extended
                and self.backstepping.analytic and jac is not None):
            self.levels = level_constants(cfg, self.backstepping.form_num, self.sigma_gain,
                                          ps.observer_substeps)
        self.observers = [self.observer] + [
            Observer(m, eta, cfg.L, cfg.extended, ps.observer_substeps, jac,
                     as_printed=cfg.as_printed) for eta, _, _ in self.levels[1:]]
        self.kernels = [self.kernel] + [None] * (len(self.levels) - 1)
        n_obs = self.observer.n
        self._x_bounds = cfg.x_bound * (2.0 / cfg.eta) ** np.minimum(np.arange(n_obs), m)
        self._x_names = [f"x_hat[{i + 1}]" for i in range(m)] + (["sigma_hat"] if cfg.extended
                                                                  else [])
        self.fast = FastStep(self, self.kernel) if FastStep.applies(self) else None
        self.fasts = [self.fast] + [None] * (len(self.levels) - 1)
        self._all_outputs = None               # (names, reader) of outputs(), made on first use
        # diag layout: y_d | z (m) | x_d (m) | f_hat (m) | g_hat (m)
        self._diag_len = 1 + 4 * m

    # ---- state ---------------------------------------------------------------------------------
    def initial_state(self) -> ControllerState:
        cfg, m = self.config, self.m
        n_svf = m + 1
        tracking_from_start = self.n_comm == 0
        P = []
        for mdl, act in zip(self.models, self.active):
            if tracking_from_start and act is not None:
                P.append(self.per_sample.track_P0 * np.eye(len(act)))
            else:
                ps = self.per_sample
                P.append((ps.track_P0 if tracking_from_start else ps.P0) * np.eye(mdl.n_params))
        return ControllerState(
            k=0, xe=np.zeros(self.observer.n), theta=[mdl.theta0.copy() for mdl in self.models],
            P=P, wy=np.zeros(n_svf), wu=np.zeros(n_svf), wr=np.zeros(cfg.ref_order),
            K=np.full((m, self.n_w), cfg.K0), mem=np.full(m + 1, np.nan), cf=np.full((m, 2), np.nan),
            y_prev=0.0, u=0.0, phase=PHASE_TRACKING if tracking_from_start else PHASE_COMMISSIONING,
            diag=np.zeros(self._diag_len), xi=np.zeros(m),
            theta_ref=[mdl.theta0.copy() for mdl in self.models], id_level=math.nan, k_change=-1,
            nu=np.zeros(n_svf), nu_scale=1.0, hist=np.zeros((self.n_hist, self.observer.n + 1)))

    def time(self, state: ControllerState) -> float:
        """Time of the next sample (tracking time; negative while commissioning)."""
        return (state.k - self.n_comm) * self.config.T

    # ---- model ---------------------------------------------------------------------------------
    def _model(self, theta: list):
        """``F_hat(x, u)`` and ``grad F_hat_1(x)`` of the identified (or exact) model."""
        s, m = self.config.structure, self.m
        if self.exact is not None:
            exact = self.exact

            def F_exact(x, u):
                drift, gm = exact(x)
                out = np.array(drift, dtype=float)
                out[m - 1] += gm * u
                return out
            return F_exact, None
        th = {mdl.i: t for mdl, t in zip(self.models, theta)}
        mdl_of = self.model_by_eq
        fv = [f.value if isinstance(f, Known) else None for f in s.f]
        gv = [g.value if isinstance(g, Known) else None for g in s.g]

        def F(x, u):
            out = np.empty(m)
            for i in range(m):
                w = x[i + 1] if i < m - 1 else u
                mdl = mdl_of.get(i + 1)
                if mdl is None:
                    out[i] = fv[i] + gv[i] * w
                else:
                    t = th[i + 1]
                    out[i] = mdl.f_value(x, t) + mdl.g_value(x, t) * w
            return out

        def grad_F1(x):
            mdl = mdl_of.get(1)
            e = np.zeros(m)
            if mdl is None:
                e[1] = gv[0]
                return e
            t = th[1]
            _, gf = mdl.f_grad(x, t)
            gval, gg = mdl.g_grad(x, t)
            out = gf + x[1] * gg
            out[1] += gval
            return out
        return F, grad_F1

    # ---- the step ------------------------------------------------------------------------------
    def step(self, state: ControllerState, y: float, y_ref: float | None = None, *,
             after_gap: bool = False) -> float:
        """Take the sample ``y_k``, advance every part, and return ``u_k`` (to hold until k+1).

        ``after_gap``: the first measurement after samples :meth:`bridge` bridged. The stuck-sensor
        test compares successive measurements ``T`` apart; across bridged samples they are not, so
        it restarts there instead of counting a repeated value.

        Raises
        ------
        ControllerError
            Non-finite ``y`` or a numerical failure; ``state`` is then left as it was.
        """
        y = float(y)
        if math.isinf(y):
            raise ControllerError(f"measurement y={y!r} at tracking time {self.time(state):.4f} s "
                                  "is not finite")
        if math.isnan(y):
            if state.k == 0:
                raise ControllerError("the first measurement y is missing (NaN): nothing to start from")
            if state.missing >= self.per_sample.max_missing:
                raise ControllerError(
                    f"measurement y missing (NaN) for {state.missing + 1} consecutive samples at "
                    f"tracking time {self.time(state):.4f} s ({self._max_missing_text()})")
        self._check_bounds(state)
        fast = self.fast if state.level == 0 else self._fast_at(state.level)
        if fast is not None and y == y and state.k > 0 and state.missing == 0:
            # A repeated value (an encoder at rest) is an ordinary sample unless it makes the
            # sensor stuck (_freeze_check): the kernel takes it, the repeat count is kept here.
            frozen, freeze_yd = 0, state.freeze_yd
            if y == state.y_raw and not after_gap:   # (after bridged samples: a new start)
                if state.sensor_ok != 1.0:
                    frozen = -1
                else:
                    yd_prev = float(state.diag[0])
                    if state.frozen == 0:
                        freeze_yd = yd_prev
                    frozen = state.frozen + 1
                    if (frozen * self.config.T >= self.config.stuck_time
                            and abs(yd_prev - freeze_yd) > self.config.stuck_motion):
                        frozen = -1              # stuck: bridged on the numpy path
            t_idx = state.k - self.n_comm
            r = 0.0
            if t_idx > 0:
                if self.config.ref_source == "external":
                    r = math.nan if y_ref is None else float(y_ref)
                else:
                    r = self.reference.square(t_idx)
            if r == r and frozen >= 0:           # an invalid reference: the numpy path says why
                row = (state.xe.copy(), state.u) if frozen else None
                u = fast.step(state, y, r)
                if u is not None:
                    if frozen:
                        state.frozen, state.freeze_yd = frozen, freeze_yd
                        hrow = state.hist[(frozen - 1) % self.n_hist]
                        hrow[:-1] = row[0]
                        hrow[-1] = row[1]
                    return u
        with np.errstate(all="ignore"):         # non-finite results are detected and reported
            if after_gap:
                return self._step(state, y, y_ref, after_gap=True)
            return self._step(state, y, y_ref)

    def bridge(self, state: ControllerState, y: float = math.nan, y_ref: float | None = None,
               identify: bool = True) -> float:
        """A sample that no communication point reaches (a master step longer than ``T``).

        ``y`` is the value to use for it: NaN bridges it on the model as a dropped sample is (the
        observer runs open loop, the filters take its estimate of y, no identification); a number
        (e.g. y interpolated between the communication points around it) is used as a measurement,
        with identification only if ``identify``. Either way it is scheduled, not a sensor fault:
        ``sensor_ok`` = 0 for it, it does not count toward ``max_missing`` nor enter the
        stuck-sensor test, and the control stays ``u_(k-1)``, which the master holds over its step
        (``K_hat`` holds with it). Returns that held ``u``.

        Raises
        ------
        ControllerError
            Before the first sample (nothing to bridge from), a non-finite ``y`` other than NaN, or
            a numerical failure; ``state`` is then left as it was.
        """
        y = float(y)
        if state.k == 0:
            raise ControllerError("the first sample cannot be bridged: it needs a measurement y")
        if math.isinf(y):
            raise ControllerError(f"bridged sample y={y!r} at tracking time "
                                  f"{self.time(state):.4f} s is not finite")
        with np.errstate(all="ignore"):
            return self._step(state, y, y_ref, bridged=True, identify=identify)

    def _step(self, state: ControllerState, y: float, y_ref: float | None,
              bridged: bool = False, after_gap: bool = False, identify: bool = True) -> float:
        cfg, m, T = self.config, self.m, self.config.T
        work = state.copy()
        F, grad_F1 = self._model(work.theta if self._observer_uses_model(work) else self.theta_prior)
        missing = math.isnan(y)
        if bridged:
            pass                              # scheduled: no stuck-sensor test
        elif not missing and work.k > 0 and after_gap:
            work.y_raw, work.frozen = y, 0
        elif not missing and work.k > 0:
            self._freeze_check(work, y)
            if work.sensor_ok == 0.0 and work.frozen > 0:
                missing = True                # a stuck sensor's samples are not measurements
                if work.missing == 0:
                    self._undo_frozen(work, F, grad_F1)
                if work.missing >= self.per_sample.max_missing:
                    raise ControllerError(
                        f"measurement y stuck at {y!r} and bridged for {work.missing} samples at "
                        f"tracking time {self.time(work):.4f} s ({self._max_missing_text()})")
        if work.k == 0:
            self._start(work, y)
        else:
            u_prev = work.u
            if missing:
                # A dropped (or stuck) sample: the observer runs on its model alone, the filters
                # take its estimate of y, identification pauses (and for id_recover samples after).
                # A bridged one (scheduled, see bridge()) pauses it for this sample only.
                if not bridged:
                    work.missing += 1
                    work.id_quiet = self.per_sample.id_recover
                self._advance_observer(work, work.y_prev, u_prev, F, grad_F1, open_loop=True)
                y = float(work.xe[0])
                if self.C is not None:
                    self.svf_y.advance(work.wy, work.y_prev, y)
                    self.svf_u.advance(work.wu, u_prev, u_prev)
            else:
                reacquired = work.missing > 0 and not bridged
                if not bridged:
                    work.missing = 0
                if self.C is not None:
                    self.svf_y.advance(work.wy, work.y_prev, y)
                    self.svf_u.advance(work.wu, u_prev, u_prev)
                    if self._identifying(work) and work.id_quiet == 0 and identify:
                        self._rls_filter(work, y)
                if reacquired:
                    # After a bridge the model's estimate of y is off by what it could not
                    # predict: shift it onto the measurement instead of feeding the jump to the
                    # high-gain injection (whose peaking would reach u through 1/eta^4).
                    self._advance_observer(work, work.y_prev, u_prev, F, grad_F1, open_loop=True)
                    work.xe[0] = y
                else:
                    self._advance_observer(work, y, u_prev, F, grad_F1)
            if work.id_quiet > 0 and not missing and not bridged:
                work.id_quiet -= 1
            if work.phase == PHASE_TRACKING:
                self._advance_identified_system(work, u_prev, F)
            if (cfg.identify and cfg.id_data == "observer" and self._identifying(work)
                    and not missing and work.id_quiet == 0 and identify):
                self._rls_observer(work, y, u_prev, F, grad_F1)
        t_idx = work.k - self.n_comm
        if t_idx == 0 and work.phase == PHASE_COMMISSIONING:
            self._start_tracking(work)
        x = work.xe[:m]
        if t_idx < 0:
            if self.adaptive is not None:
                u = self.adaptive(work.comm, work.k, y, float(work.xe[1]), bridged)
            else:
                u = self.excitation(work.k * T) if work.k < self.n_excite else 0.0
            out = None
            self._sensor_check(work, y, 0.0, missing)
        else:
            if cfg.ref_source == "external":
                r = float("nan") if y_ref is None else float(y_ref)
                if not math.isfinite(r):
                    raise ControllerError(f"external reference y_ref={y_ref!r} is not finite")
                if t_idx == 0:
                    work.wr[:] = 0.0
                    work.wr[0] = r
            else:
                r = self.reference.square(t_idx)
            yd = self.reference.derivatives(work.wr, r)
            self.reference.advance(work.wr, r)
            sigma_comp = self.sigma_gain * work.xe[m] if cfg.extended else 0.0
            fg = None
            if self.kernel is not None:
                fg = self.kernel.last(work.theta[0], x)
            if self.exact is not None:
                drift, gm = self.exact(x)
                fg = (float(drift[m - 1]), float(gm))
            K_before = work.K.copy()
            out = self.backstepping.control(
                x, sigma_comp, yd, {mdl.i: t for mdl, t in zip(self.models, work.theta)},
                work.K, work.mem, work.cf, fg_last=fg)
            u = out["u"]
            if abs(u) > cfg.u_max:
                work.K[:] = K_before          # anti-windup: the adaptive bounds hold while saturated
            self._sensor_check(work, y, yd[0], missing)
            work.diag[0] = yd[0]
            work.diag[1:1 + m] = out["z"]
            work.diag[1 + m:1 + 2 * m] = out["x_d"]
        if bridged:
            # the master holds the torque of the last measured sample over its whole step
            u = state.u
            work.sensor_ok = 0.0
            if out is not None:
                work.K[:] = K_before
                work.mem[m] = u
        if math.isfinite(cfg.u_max):
            u = min(max(u, -cfg.u_max), cfg.u_max)
        a = self.levels[work.level][1]
        if a > 0.0 and t_idx >= 0:
            u = a * work.u + (1.0 - a) * u      # output filter of the smoothing level
        if not math.isfinite(u):
            raise ControllerError(f"control u={u!r} at tracking time {t_idx * T:.4f} s is not "
                                  f"finite (x_hat={x!r})")
        self._identified_diag(work)
        work.u, work.y_prev = u, y
        work.k += 1
        _assign(state, work)
        return u

    # ---- pieces --------------------------------------------------------------------------------
    def _advance_observer(self, work: ControllerState, y: float, u_prev: float, F, grad_F1,
                          open_loop: bool = False) -> None:
        cfg, T = self.config, self.config.T
        if self.kernel is not None:
            km = self.kernel if work.level == 0 else self._kernel_at(work.level)
            theta = work.theta[0] if self._observer_uses_model(work) else self.theta_prior[0]
            rc = km.observer_advance(theta, work.xe, work.y_prev, y, u_prev, T,
                                     self.per_sample.observer_substeps, open_loop)
            if rc:
                raise ControllerError(f"observer state became non-finite: {work.xe!r}"
                                      if rc == 2 else "ANFIS firing strengths vanish "
                                      f"(x_hat={work.xe!r} far outside the premise range)")
        else:
            self.observers[work.level].advance(work.xe, work.y_prev, y, u_prev, T, F, grad_F1,
                                               open_loop)

    def _max_missing_text(self) -> str:
        cfg = self.config
        if self.per_sample.max_missing == cfg.max_missing:
            return f"max_missing={cfg.max_missing}"
        return (f"max_missing={cfg.max_missing} per {T_REF} s, "
                f"{self.per_sample.max_missing} samples at T={cfg.T}")

    def _freeze_check(self, s: ControllerState, y: float) -> None:
        """Before anything learns from ``y``: count repeats of the same value.

        Repeated for ``stuck_time`` while y_d moved by more than ``stuck_motion``, the sensor is
        flagged stuck (``sensor_ok = 0``) and its samples are bridged on the model like missing
        ones (identification paused) until y changes again.
        """
        repeated = y == s.y_raw
        s.y_raw = y
        if not repeated:
            s.frozen = 0
            s.sensor_ok = 1.0
            return
        yd = float(s.diag[0])
        if s.frozen == 0:
            s.freeze_yd = yd
        s.frozen += 1
        row = s.hist[(s.frozen - 1) % self.n_hist]
        row[:-1] = s.xe
        row[-1] = s.u
        if (s.frozen * self.config.T >= self.config.stuck_time
                and abs(yd - s.freeze_yd) > self.config.stuck_motion):
            s.sensor_ok = 0.0

    def _undo_frozen(self, s: ControllerState, F, grad_F1) -> None:
        """The sensor was just flagged stuck: the observer took its repeated samples as
        measurements (a link that stopped dead). Go back to the observer state before the first
        of them (as far as the ring reaches) and bridge those samples on the model with the
        controls that were held, as if they had been missing."""
        f, h = s.frozen, self.n_hist
        j0 = max(1, f - h + 1)
        s.xe[:] = s.hist[(j0 - 1) % h][:-1]
        for j in range(j0, f):
            u_j = float(s.hist[(j - 1) % h][-1])
            self._advance_observer(s, s.y_prev, u_j, F, grad_F1, open_loop=True)

    def _sensor_check(self, s: ControllerState, y: float, yd: float, missing: bool) -> None:
        """``sensor_ok`` after the sample: 0 for a missing or stuck measurement."""
        if missing:
            s.sensor_ok = 0.0
        elif s.frozen == 0:
            s.sensor_ok = 1.0

    def _start(self, s: ControllerState, y: float) -> None:
        cfg = self.config
        if cfg.x0 is None:
            s.xe[:] = 0.0
            s.xe[0] = y
        else:
            s.xe[:self.m] = cfg.x0
        if self.C is not None:
            s.wy[:] = self.svf_y.rest_state(y)
            s.wu[:] = 0.0

    def _start_tracking(self, s: ControllerState) -> None:
        cfg, m = self.config, self.m
        if cfg.extended and not cfg.observer_model_while_commissioning and self.exact is None:
            # Bumpless hand-over: sigma_hat carried the whole model error while the observer ran on
            # the prior model; the part the identified model now explains is taken out of it.
            x, u = s.xe[:m], s.u
            F_prior, _ = self._model(self.theta_prior)
            F_id, _ = self._model(s.theta)
            s.xe[m] -= (F_id(x, u)[m - 1] - F_prior(x, u)[m - 1]) / self.sigma_gain
        if cfg.extrapolate_rules and cfg.identify and s.P[0].shape[0] == self.models[0].n_params:
            for mdl, t, P in zip(self.models, s.theta, s.P):
                mdl.extrapolate_rules(t, P, self.per_sample.P0)
        s.level = self._smoothing_level(s)
        s.phase = PHASE_TRACKING
        s.xi = s.xe[:m].copy()
        s.theta_ref = [t.copy() for t in s.theta]
        s.id_level, s.k_change = math.nan, -1
        for j, (mdl, act) in enumerate(zip(self.models, self.active)):
            n = mdl.n_params if act is None else len(act)
            s.P[j] = self.per_sample.track_P0 * np.eye(n)

    def _check_bounds(self, s: ControllerState) -> None:
        """Refuse to go on from a state whose estimates ran away (bounded internals).

        For a measurement that no plant of the class could produce (a sensor fault, a made-up
        signal) the controller's own loop -- observer, model, control law -- is not stable:
        without this its estimates grow without bound. Every estimate has a bound far beyond any
        plausible motion (``x_bound`` for ``x_hat_1``, times ``2/eta`` per derivative, the same
        again for ``sigma_hat``; ``u_bound`` for u): the first step from a state beyond one stops
        with an error naming it (the state is kept as it was).
        """
        xe, b = s.xe, self._x_bounds
        if not (np.all(np.abs(xe) <= b) and abs(s.u) <= self.config.u_bound):
            names = self._x_names
            for j in range(len(xe)):
                if not abs(xe[j]) <= b[j]:
                    raise ControllerError(
                        f"the estimate {names[j]}={xe[j]:.4g} ran away (bound {b[j]:.3g}) at "
                        f"t={self.time(s) - self.config.T:.4f} s: the measurements are not those "
                        "of a plant the controller can follow (sensor fault, or a plant beyond "
                        "its class); x_hat=" + np.array2string(xe, precision=4))
            raise ControllerError(
                f"the control u={s.u:.4g} ran away (u_bound {self.config.u_bound:g}) at "
                f"t={self.time(s) - self.config.T:.4f} s: the measurements are not those of a "
                "plant the controller can follow (sensor fault, or a plant beyond its class)")

    def _smoothing_level(self, s: ControllerState) -> int:
        """The first level whose predicted noise-induced RMS du is within ``du_noise``
        (noise.py), from the noise measured while commissioning and the identified input gain."""
        if len(self.levels) == 1:
            return 0
        noise = AdaptiveExcitation.noise_std(s.comm)
        mdl = self.models[0]
        g = abs(mdl.g_value(s.xe[:self.m], s.theta[0]))
        g = max(g, self.config.g_min, 1e-300)
        for j, (_, _, S) in enumerate(self.levels):
            if math.isfinite(S) and noise * S / g <= self.config.du_noise:
                return j
        finite = [j for j, (_, _, S) in enumerate(self.levels) if math.isfinite(S)]
        return min(finite, key=lambda j: self.levels[j][2]) if finite else 0

    def _kernel_at(self, level: int):
        km = self.kernels[level]
        if km is None:
            obs = self.observers[level]
            km = self.kernels[level] = KernelModel(self.kernel.lib, self.config.structure,
                                                   self.models[0], obs.gain, obs.jac_inv)
        return km

    def _fast_at(self, level: int):
        if self.fast is None:
            return None
        fast = self.fasts[level]
        if fast is None:
            fast = self.fasts[level] = FastStep(self, self._kernel_at(level))
        return fast

    def _advance_identified_system(self, s: ControllerState, u: float, F) -> None:
        """RK4 of the identified system (4), ``xi' = F_hat(xi, u)``, over one sample."""
        xi = s.xi
        if not np.all(np.isfinite(xi)):
            return                       # the identified model drifted away: shown as a gap
        if self.kernel is not None:
            xi = xi.copy()
            rc = self.kernel.model_advance(s.theta[0], xi, u, self.config.T,
                                           self.per_sample.observer_substeps)
            s.xi = xi if rc == 0 and np.all(np.abs(xi) < 1e6) else np.full(self.m, np.nan)
            return
        nsub = self.per_sample.observer_substeps
        dt = self.config.T / nsub
        try:
            for _ in range(nsub):
                k1 = F(xi, u)
                k2 = F(xi + 0.5 * dt * k1, u)
                k3 = F(xi + 0.5 * dt * k2, u)
                k4 = F(xi + dt * k3, u)
                xi = xi + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        except ControllerError:
            xi = np.full(self.m, np.nan)
        s.xi = xi if np.all(np.abs(xi) < 1e6) else np.full(self.m, np.nan)

    def _observer_uses_model(self, s: ControllerState) -> bool:
        return s.phase == PHASE_TRACKING or self.config.observer_model_while_commissioning

    def _identifying(self, s: ControllerState) -> bool:
        if not self.config.identify:
            return False
        if s.phase == PHASE_COMMISSIONING:
            return s.k <= self.n_excite          # frozen while the plant settles
        return self.config.track_adapt != "none"

    def _rls_args(self, s: ControllerState, j: int):
        cfg = self.config
        if s.phase == PHASE_COMMISSIONING:
            ps = self.per_sample
            return ps.lam, ps.p_min, ps.p_max, None, "exponential"
        ps = self.per_sample
        return ps.track_lam, ps.track_p_min, ps.track_p_max, self.active[j], cfg.track_forgetting

    def _rls_filter(self, s: ControllerState, y: float) -> None:
        m = self.m
        dy = self.svf_y.derivatives(s.wy, y)                 # y_f .. y_f^(m+1)
        v = np.concatenate([dy[:m + 1], [1.0]])
        xs = self.C @ v                                      # x_1..x_m, x_m'
        uf = s.wu[0]
        mdl = self.models[0]
        phi, target = mdl.regression(xs[:m], uf, xs[m])
        if s.phase == PHASE_TRACKING and self.detector is not None:
            if self._change_and_restart(s, phi, target):
                return
        lam, pmin, pmax, act, forgetting = self._rls_args(s, 0)
        rls_update(s.theta[0], s.P[0], phi, target, lam, pmin, pmax,
                   mdl.lower if mdl.has_bounds else None, mdl.upper if mdl.has_bounds else None, act,
                   self.config.rls_normalize, forgetting)

    def _change_detection_setup(self) -> None:
        """Constants of the change test and of the restart (filter data, equation m only)."""
        cfg, m = self.config, self.m
        self.detector = None
        if not (cfg.change_threshold > 0 and self.C is not None and cfg.track_adapt != "none"):
            return
        self.detector = ChangeDetector(cfg.change_threshold, cfg.change_floor, cfg.change_window,
                                       cfg.T)
        self.n_holdoff = int(round(cfg.change_holdoff / cfg.T))
        self.n_restart = int(round(cfg.change_restart_time / cfg.T))
        mdl, act = self.models[0], self.active[0]
        n, n_svf = mdl.n_params, m + 1
        act = np.arange(n) if act is None else act
        # restart vector [theta; nu]: the adapting consequents and every filter-transient term
        self.restart_active = np.concatenate([act, n + np.arange(n_svf)])
        self.restart_lower = np.concatenate([mdl.lower, np.full(n_svf, -np.inf)])
        self.restart_upper = np.concatenate([mdl.upper, np.full(n_svf, np.inf)])

    def _change_and_restart(self, s: ControllerState, phi: np.ndarray, target: float) -> bool:
        """Test for an abrupt plant change; while a restart runs, do its RLS step.

        On a detected change (not within ``change_holdoff`` of the last one) the consequents go
        back to their values at the start of tracking (``change_fallback``), and for
        ``change_restart_time`` the adapting consequents are re-estimated from ``change_P0 I``
        together with free coefficients ``nu`` of the filter's free-response modes, which carry
        the old plant's part of the filtered data (identifier.py). sigma_hat is left alone: it
        estimates the error of the model against the plant before the change.

        Returns
        -------
        bool
            True when this sample's update was the restart's (no ordinary update then).
        """
        cfg, n_svf = self.config, self.m + 1
        theta = s.theta[0]
        ms = math.sqrt(1.0 + float(phi @ phi))
        change, s.id_level = self.detector.test(float(target - phi @ theta) / ms, s.id_level)
        since = s.k - s.k_change
        if change and (s.k_change < 0 or since > self.n_holdoff):
            s.k_change, since = s.k, 0
            if cfg.change_fallback:
                for t, ref in zip(s.theta, s.theta_ref):
                    t[:] = ref
            s.P[0] = self.per_sample.change_P0 * np.eye(len(self.restart_active))
            s.nu[:] = 0.0
            s.nu_scale = ms
        if s.k_change < 0:
            return False
        if since >= self.n_restart:                  # restart over: drop the transient terms
            if s.P[0].shape[0] == len(self.restart_active):
                a = len(self.restart_active) - n_svf
                s.P[0] = s.P[0][:a, :a].copy()
                s.nu[:] = 0.0
            return False
        basis = s.nu_scale * filter_transient_basis(cfg.svf_lambda, n_svf, (since + 1) * cfg.T)
        aug = np.concatenate([theta, s.nu])
        rls_update(aug, s.P[0], np.concatenate([phi, basis]), target, self.per_sample.track_lam,
                   0.0, np.inf,
                   self.restart_lower, self.restart_upper, self.restart_active, cfg.rls_normalize,
                   cfg.track_forgetting)
        theta[:] = aug[:len(theta)]
        s.nu[:] = aug[len(theta):]
        return True

    def _rls_observer(self, s: ControllerState, y: float, u: float, F, grad_F1) -> None:
        m = self.m
        xdot = self.observer.rhs(s.xe, y, u, F, grad_F1)
        x = s.xe[:m]
        for j, mdl in enumerate(self.models):
            i = mdl.i
            w = x[i] if i < m else u
            phi, target = mdl.regression(x, w, xdot[i - 1])
            lam, pmin, pmax, act, forgetting = self._rls_args(s, j)
            rls_update(s.theta[j], s.P[j], phi, target, lam, pmin, pmax,
                       mdl.lower if mdl.has_bounds else None, mdl.upper if mdl.has_bounds else None, act,
                       self.config.rls_normalize, forgetting)
        if not all(np.all(np.isfinite(t)) for t in s.theta):
            raise ControllerError("identifier consequents became non-finite")

    def _identified_diag(self, s: ControllerState) -> None:
        m, x = self.m, s.xe[:self.m]
        off_f, off_g = 1 + 2 * m, 1 + 3 * m
        for i in range(1, m + 1):
            mdl = self.model_by_eq.get(i)
            if mdl is None:
                s.diag[off_f + i - 1] = self.config.structure.f[i - 1].value
                s.diag[off_g + i - 1] = self.config.structure.g[i - 1].value
            elif self.kernel is not None:
                s.diag[off_f + i - 1], s.diag[off_g + i - 1] = self.kernel.last(s.theta[0], x)
            else:
                j = self.models.index(mdl)
                s.diag[off_f + i - 1] = mdl.f_value(x, s.theta[j])
                s.diag[off_g + i - 1] = mdl.g_value(x, s.theta[j])

    # ---- outputs -------------------------------------------------------------------------------
    # Each output is read from a base row of the state: u, phase, t, y_i, sensor_ok, K_hat,
    # then x_hat (all n), then diag (y_d | z | x_d | f_hat | g_hat, see __init__), then the
    # constants of output_reader.
    _XE = 6

    def _output_positions(self) -> dict[str, int]:
        """``{output name: its position in the base row}``, in the outputs' fixed order."""
        m, XE = self.m, self._XE
        DG = XE + self.observer.n
        pos = {"u": 0, "y_d": DG, "phase": 1, "t": 2}
        for i in range(1, m + 1):
            pos[f"x_hat[{i}]"] = XE + i - 1
            pos[f"z[{i}]"] = DG + i
            if i >= 2:
                pos[f"x_d[{i}]"] = DG + m + i
        for kind, i in self.config.structure.identified():
            pos[f"{kind}_hat[{i}]"] = DG + (1 + 2 * m if kind == "f" else 1 + 3 * m) + i - 1
        pos["y_i"], pos["sensor_ok"] = 3, 4
        if self.config.extended:
            pos["sigma_hat"] = XE + m
        pos["K_hat"] = 5
        return pos

    def output_names(self) -> list[str]:
        """The controller's outputs (FMU output names), in a fixed order."""
        return list(self._output_positions())

    def known_outputs(self) -> dict[str, float]:
        """``{"f_hat[i]": value, "g_hat[i]": value}`` of the functions this configuration knows
        (not identified): their constant values."""
        s, known = self.config.structure, {}
        for i in range(1, self.m + 1):
            for kind, fn in (("f", s.f[i - 1]), ("g", s.g[i - 1])):
                value = getattr(fn, "value", None)
                if value is not None:
                    known[f"{kind}_hat[{i}]"] = float(value)
        return known

    def output_reader(self, names) -> Callable[[ControllerState], list]:
        """A function of the state giving the outputs ``names`` as a list of floats: one gather per
        read, no per-name Python call. A name of a function this configuration knows gives its
        known value (:meth:`known_outputs`); a name it does not have at all (another
        configuration's) gives 0.0."""
        n_comm, T = self.n_comm, self.config.T
        pos = self._output_positions()
        known = self.known_outputs()
        constants = sorted({known.get(name, 0.0) for name in names if name not in pos})
        first = self._XE + self.observer.n + self._diag_len   # constants follow the diag
        gather = [pos[name] if name in pos else first + constants.index(known.get(name, 0.0))
                  for name in names]

        def read(s: ControllerState) -> list:
            base = [s.u, float(s.phase), (s.k - 1 - n_comm) * T, float(s.xi[0]), s.sensor_ok,
                    sum(map(abs, s.K.ravel().tolist()))]
            base += s.xe.tolist()
            base += s.diag.tolist()
            base += constants
            return [base[i] for i in gather]
        return read

    def outputs(self, state: ControllerState) -> dict[str, float]:
        """Named outputs after the last step (FMU output names)."""
        if self._all_outputs is None:          # built once: simulate() asks every sample
            names = self.output_names()
            self._all_outputs = (names, self.output_reader(names))
        names, read = self._all_outputs
        return dict(zip(names, read(state)))


def _assign(dst: ControllerState, src: ControllerState) -> None:
    """Commit a successfully computed step (the state is untouched when a step fails)."""
    dst.__dict__.update(src.__dict__)
