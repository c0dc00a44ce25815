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

Everything that evolves is in :class:`~fmu_src.core.state.ControllerState`; :class:`Controller`
holds only derived constants of a validated :class:`~fmu_src.core.configs.ControllerConfig`. A
state can be copied, serialised to bytes and restored, which is what an FMU's get/set/serialize
state and reset need.

This module builds the controller and runs the step's sequence; the stages are one module each,
mixed into :class:`Controller`: :mod:`.commissioning` (first sample, start of tracking),
:mod:`.sensors` (missing and stuck samples, runaway estimates), :mod:`.estimation` (model,
observer, identified system, RLS), :mod:`.restarts` (change detection and restart),
:mod:`.control` (reference and control law of a tracking sample), :mod:`.outputs` (named
outputs); the control law itself is :mod:`.backstepping`, the state :mod:`.state`.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from .backstepping import Backstepping, BacksteppingGains
from .commissioning import Commissioning
from .configs import ControllerConfig
from .control import Control
from .errors import ControllerError, check
from .estimation import Estimation
from .excitation import AdaptiveExcitation, Excitation
from .identifier import EquationModel, chain_map, equation_models
from .kernel import FastStep, KernelModel
from .kernel import load as load_kernel
from .noise import level_constants
from .observer import Observer
from .outputs import Outputs
from .reference import Reference
from .restarts import ChangeRestarts
from .sensors import SensorChecks
from .state import PHASE_COMMISSIONING, PHASE_TRACKING, ControllerState, assign
from .svf import StateVariableFilter

__all__ = ["Controller"]

ADAPTIVE_MIN_TIME = 4.0   # [s] of excitation below which adaptive commissioning is the fixed one


class Controller(Commissioning, SensorChecks, Estimation, ChangeRestarts, Control, Outputs):
    """Derived constants of a configuration, and the step function.

    Parameters
    ----------
    config : ControllerConfig
    model : callable, optional
        ``model(x_hat, u) -> x_hat'`` replacing the identified model in the observer and
        ``(f_m, g_m)`` in the control law (exact-model baseline); signature
        ``model(x) -> (F_without_u, g_m)`` with ``F_without_u`` shape (m,). Default: identified.
        A model declaring ``kernel_plant = (kind, told parameters)`` of a plant the compiled
        kernel has (:class:`.kernel.KernelModel`) runs on the kernel too.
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
        lib = load_kernel() if use_kernel else None
        # an exact model runs on the kernel when it declares a plant kind the kernel has
        # (kernel_plant, KernelModel.applies), else on the numpy path
        if lib is not None and KernelModel.applies(lib, s, self.models, model):
            self.kernel = KernelModel(lib, s, self.models[0], self.observer.gain,
                                      self.observer.jac_inv, exact=model)
        self._change_detection_setup()
        # repeated samples remembered (to undo a stuck sensor's samples before it was flagged)
        self.n_hist = int(math.ceil(cfg.stuck_time / cfg.T - 1e-9)) + 2
        self._jac = jac
        n_obs = self.observer.n
        self._x_bounds = cfg.x_bound * (2.0 / cfg.eta) ** np.minimum(np.arange(n_obs), m)
        self._x_bound_list = self._x_bounds.tolist()
        self._x_names = [f"x_hat[{i + 1}]" for i in range(m)] + (["sigma_hat"] if cfg.extended
                                                                  else [])
        self._all_outputs = None               # (names, reader) of outputs(), made on first use
        # diag layout: y_d | z (m) | x_d (m) | f_hat (m) | g_hat (m)
        self._diag_len = 1 + 4 * m

    # ---- built on first use ---------------------------------------------------------------------
    # (a controller built for its output names and initial outputs, as an FMU does when it is
    # instantiated, needs neither: no discretisation, no scipy)
    @functools.cached_property
    def levels(self) -> list[tuple[float, float, float]]:
        """Smoothing levels (noise.py) ``(eta, a, S)``: observer bandwidth and output filter,
        chosen at the start of tracking from the noise measured while commissioning; level 0 is
        the design itself."""
        cfg = self.config
        if (math.isfinite(cfg.du_noise) and self.adaptive is not None and cfg.extended
                and self.backstepping.analytic and self._jac is not None):
            return level_constants(cfg, self.backstepping.form_num, self.sigma_gain,
                                   self.per_sample.observer_substeps)
        return [(cfg.eta, 0.0, math.nan)]

    @functools.cached_property
    def observers(self) -> list[Observer]:
        cfg = self.config
        return [self.observer] + [
            Observer(self.m, eta, cfg.L, cfg.extended, self.per_sample.observer_substeps,
                     self._jac, as_printed=cfg.as_printed) for eta, _, _ in self.levels[1:]]

    @functools.cached_property
    def kernels(self) -> list:
        return [self.kernel] + [None] * (len(self.levels) - 1)

    @functools.cached_property
    def fast(self) -> FastStep | None:
        """The kernel's one-call step of level 0, where it applies."""
        return FastStep(self, self.kernel) if FastStep.applies(self) else None

    @functools.cached_property
    def fasts(self) -> list:
        return [self.fast] + [None] * (len(self.levels) - 1)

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
            u = self._excitation_u(work, y, bridged)
            out = K_before = None
            self._sensor_check(work, y, 0.0, missing)
        else:
            u, out, K_before, yd0 = self._control(work, y_ref, t_idx)
            self._sensor_check(work, y, yd0, missing)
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
        assign(state, work)
        return u
