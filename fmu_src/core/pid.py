"""Discrete PID on the measured output: a baseline with the adaptive controller's ``y -> u`` interface

Per sample ``k`` (period ``T``; tracking time ``t_k = (k - n_commissioning) T``)::

    e_k   = y_d,k - y_k                                    tracking error            [rad]
    P_k   = Kp e_k
    D_k   = a D_(k-1) + Kd (1 - a) (e_k - e_(k-1)) / T,  a = Tf / (Tf + T)
            (backward-Euler discretisation of Kd s / (Tf s + 1); e_(-1) = e_0: no kick at start)
    F_k   = ff[1] y_d + ff[2] y_d' + ff[3] y_d'' + ff[4] y_d'''    reference feed-forward
    v_k   = P_k + I_k + D_k + F_k                          unsaturated control
    u_k   = min(max(v_k, -u_max), u_max)                   applied control, held over [t_k, t_(k+1))
    I_(k+1) = I_k + T (Ki e_k + (u_k - v_k) / Tt)          forward Euler; back-calculation
                                                           anti-windup with tracking time Tt

``y_d`` and its derivatives come from the adaptive controller's reference generator
(:class:`fmu_src.core.reference.Reference`, the same square wave and filter, started at tracking
time 0); before tracking starts the PID regulates ``y`` to ``y_d = 0``. So the PID sees exactly the
reference the adaptive controller tracks, and a scenario runs unchanged with either.

:func:`pid_step` is the kernel; it works on floats and, elementwise, on numpy arrays (a batch of
gain candidates at once, as the tuning in :mod:`cosim.pid_tuning` does). :class:`PidController`
adds the reference and the time base with the interface of :class:`fmu_src.core.stack.Controller`
(``initial_state``, ``step``, ``outputs``).

The tuned gains (:data:`TUNED`, per controller configuration name) and how they were found:
docs/baselines.md.

References
----------
K. J. Astrom and T. Hagglund, *Advanced PID Control*, ISA 2006: derivative filter (Sec. 3.3) and
anti-windup by back-calculation (Sec. 3.5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from .errors import ConfigError
from .reference import Reference
from .state import PHASE_COMMISSIONING, PHASE_TRACKING

__all__ = ["PidGains", "PidState", "PidController", "TUNED", "pid_step"]


@dataclass(frozen=True)
class PidGains:
    """Gains of the discrete PID, validated at construction (the error names gain, value, rule).

    Kp : [u/rad]     proportional gain
    Ki : [u/(rad.s)] integral gain
    Kd : [u.s/rad]   derivative gain
    Tf : [s]         derivative filter time constant, > 0
    Tt : [s]         anti-windup tracking time constant, > 0 (inf: no anti-windup)
    u_max : [u]      output limit |u| <= u_max, > 0 (inf: none)
    ff : 4 floats    feed-forward of y_d, y_d', y_d'', y_d''' [u/rad, u.s/rad, u.s2/rad, u.s3/rad]
    """

    Kp: float
    Ki: float
    Kd: float
    Tf: float
    Tt: float
    u_max: float = math.inf
    ff: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            values = v if f.name == "ff" else (v,)
            if f.name == "ff" and (not isinstance(v, tuple) or len(v) != 4):
                raise ConfigError(f"PID gain ff={v!r}: must be 4 numbers (y_d .. y_d''')")
            for x in values:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or math.isnan(x):
                    raise ConfigError(f"PID gain {f.name}={v!r}: must be a real number")
        for name in ("Kp", "Ki", "Kd"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"PID gain {name}={v!r}: must be finite and >= 0")
        if not (math.isfinite(self.Tf) and self.Tf > 0):
            raise ConfigError(f"PID gain Tf={self.Tf!r}: must be finite and > 0")
        for name in ("Tt", "u_max"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"PID gain {name}={getattr(self, name)!r}: must be > 0")
        if not all(math.isfinite(x) for x in self.ff):
            raise ConfigError(f"PID gain ff={self.ff!r}: must be finite")

    def with_(self, **changes) -> "PidGains":
        return replace(self, **changes)


# Tuned by cosim/pid_tuning.py on the in-process loop (docs/baselines.md), keyed by the name of the
# controller configuration whose reference they track: "default" is the flexible joint
# (fmu_src/configs/flexible_joint.toml, scenario paper-payload), "dc-motor-arm" the m = 3 arm.
TUNED: dict[str, PidGains] = {
    # python -m cosim.pid_tuning --scenario a, then again --start <its result>: RMS e 0.0853 rad
    # over 0..40 s of paper-payload
    "default": PidGains(Kp=1.646, Ki=11.66, Kd=0.4922, Tf=0.01, Tt=0.8956, u_max=15.0),
    # python -m cosim.pid_tuning --scenario dc: RMS e 0.0052 rad over 0..40 s of dc-motor-arm
    "dc-motor-arm": PidGains(Kp=368.6, Ki=1000.0, Kd=93.01, Tf=0.01, Tt=0.1852, u_max=24.0),
}
TUNED["paper"] = TUNED["default"]   # the paper's configuration: same plant, same reference


def pid_step(g: PidGains, T: float, I, D, e_prev, e, u_ff=0.0):
    """One PID sample (see the module docstring); floats or numpy arrays, elementwise.

    ``g`` needs the attributes of :class:`PidGains` except ``ff``; they may be arrays (a batch).

    Returns
    -------
    u, I_next, D, v : the applied control, the integrator for the next sample, the filtered
        derivative term of this sample and the unsaturated control.
    """
    a = g.Tf / (g.Tf + T)
    D = a * D + g.Kd * (1.0 - a) * (e - e_prev) / T
    v = g.Kp * e + I + D + u_ff
    u = np.clip(v, -g.u_max, g.u_max)           # u_max = inf: no limit
    I_next = I + T * (g.Ki * e + (u - v) / g.Tt)  # Tt = inf: no anti-windup
    return u, I_next, D, v


@dataclass
class PidState:
    """Everything that changes from sample to sample (copyable, plain data + one array).

    k : samples taken; I : integrator for the next sample; D : derivative term; e_prev : last
    error (NaN: none yet);
    u, v : last applied and unsaturated control; wr : reference filter state; yd : last
    ``[y_d, y_d', y_d'', y_d''']``; phase : 0 before tracking, 1 tracking.
    """

    k: int
    I: float
    D: float
    e_prev: float
    u: float
    v: float
    wr: np.ndarray
    yd: np.ndarray
    phase: int

    def copy(self) -> "PidState":
        return replace(self, wr=self.wr.copy(), yd=self.yd.copy())


class PidController:
    """The PID with the adaptive controller's reference and time base.

    Parameters
    ----------
    gains : PidGains
    T : float  [s]  sample period
    reference : Reference  (``n_derivatives >= 3``)
    n_commissioning : int  samples before tracking starts (the PID regulates to 0 meanwhile)
    external : bool  reference from the input ``y_ref`` (smoothed by the filter) instead of the
        square wave, as the adaptive controller's ``ref_source = "external"``
    """

    def __init__(self, gains: PidGains, T: float, reference: Reference, n_commissioning: int,
                 external: bool = False):
        if not (math.isfinite(T) and T > 0):
            raise ConfigError(f"PID sample period T={T!r}: must be finite and > 0")
        self.gains, self.T, self.reference = gains, float(T), reference
        self.n_comm, self.external = int(n_commissioning), bool(external)

    @classmethod
    def from_config(cls, cfg, gains: PidGains | None = None) -> "PidController":
        """The PID tracking the reference of controller configuration ``cfg``; gains default to
        ``TUNED[cfg.name]``."""
        if gains is None:
            if cfg.name not in TUNED:
                raise ConfigError(f"PID: no tuned gains for configuration {cfg.name!r} (tuned: "
                                  f"{', '.join(sorted(TUNED))}); give Kp, Ki, Kd, Tf, Tt")
            gains = TUNED[cfg.name]
        ref = Reference(cfg.ref_order, cfg.ref_pole, cfg.ref_gain, cfg.ref_amplitude,
                        cfg.ref_period, cfg.T, 3)
        return cls(gains, cfg.T, ref, cfg.n_commissioning, cfg.ref_source == "external")

    def initial_state(self) -> PidState:
        return PidState(k=0, I=0.0, D=0.0, e_prev=math.nan, u=0.0, v=0.0,
                        wr=np.zeros(self.reference.order), yd=np.zeros(4),
                        phase=PHASE_TRACKING if self.n_comm == 0 else PHASE_COMMISSIONING)

    def time(self, state: PidState) -> float:
        """Tracking time of the next sample (negative before tracking)."""
        return (state.k - self.n_comm) * self.T

    def step(self, state: PidState, y: float, y_ref: float | None = None) -> float:
        """Take ``y_k`` and return ``u_k``; ``state`` is left unchanged when it raises."""
        y = float(y)
        if not math.isfinite(y):
            raise ValueError(f"measurement y={y!r} at tracking time {self.time(state):.4f} s is "
                             "not finite")
        t_idx = state.k - self.n_comm
        wr = state.wr.copy()
        if t_idx < 0:
            yd = np.zeros(4)
        else:
            if self.external:
                r = math.nan if y_ref is None else float(y_ref)
                if not math.isfinite(r):
                    raise ValueError(f"external reference y_ref={y_ref!r} is not finite")
                if t_idx == 0:
                    wr[:] = 0.0
                    wr[0] = r
            else:
                r = self.reference.square(t_idx)
            yd = self.reference.derivatives(wr, r)[:4]
            self.reference.advance(wr, r)
        e = float(yd[0]) - y
        e_prev = e if math.isnan(state.e_prev) else state.e_prev
        u_ff = float(np.dot(self.gains.ff, yd))
        u, I_next, D, v = pid_step(self.gains, self.T, state.I, state.D, e_prev, e, u_ff)
        u, I_next, D, v = float(u), float(I_next), float(D), float(v)
        if not all(math.isfinite(x) for x in (u, I_next, D)):
            raise FloatingPointError(f"PID output u={u!r} at tracking time {t_idx * self.T:.4f} s "
                                     "is not finite")
        state.I, state.D, state.e_prev, state.u, state.v = I_next, D, e, u, v
        state.wr, state.yd = wr, yd
        state.phase = PHASE_TRACKING if t_idx >= 0 else PHASE_COMMISSIONING
        state.k += 1
        return u

    def bridge(self, state: PidState, y: float, y_ref: float | None = None) -> float:
        """A sample no communication point reaches (a master step longer than ``T``): ``y`` is
        the value to use for it (e.g. interpolated between the communication points around it).
        The reference, the derivative filter and the integrator advance as in :meth:`step`, but
        the control stays ``u_(k-1)``, which the master holds over its step (the integrator's
        back-calculation sees the held value). Returns it; ``state`` is left unchanged when it
        raises (a non-finite ``y``)."""
        held = state.u
        work = state.copy()
        self.step(work, y, y_ref)
        if math.isfinite(self.gains.Tt):
            # the integrator's back-calculation term with the torque actually applied
            work.I += self.T * (held - work.u) / self.gains.Tt
        work.u = held
        state.__dict__.update(work.__dict__)
        return held

    def outputs(self, state: PidState) -> dict[str, float]:
        """Named outputs after the last step (FMU output names)."""
        g = self.gains
        e = 0.0 if math.isnan(state.e_prev) else state.e_prev
        return {"u": state.u, "y_d": float(state.yd[0]), "e": e, "P": g.Kp * e,
                "I": state.I, "D": state.D, "u_ff": float(np.dot(g.ff, state.yd)),
                "phase": float(state.phase), "t": (state.k - 1 - self.n_comm) * self.T}
