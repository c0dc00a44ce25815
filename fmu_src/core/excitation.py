"""Bounded excitation for the commissioning (identification) phase before tracking.

Not in the paper, which identifies in closed loop from the start. Output-only identification needs
input that excites the plant over the range it will track in; before the reference starts, the
controller drives the plant open loop with::

    u(tau) = taper(tau) * sum_j A sin(omega_j tau + phi_j) + B sin(2 pi tau / T_b)

``n`` frequencies ``omega_j`` log-spaced in ``[omega_min, omega_max]``, ``A = rms sqrt(2/n)`` so the
multisine has the requested RMS, seeded random phases, and a slow bias sine that moves the output over
its working range (for the flexible joint it must stay below the gravity torque over the gear ratio).
``taper`` is a raised-cosine ramp at both ends so the switch to tracking is smooth. The bound
``|u| <= rms sqrt(2 n) + |B|`` holds by construction.
"""
from __future__ import annotations

import math

import numpy as np

from .errors import ControllerError, check
from .limits import check_count

__all__ = ["Excitation", "AdaptiveExcitation"]


class Excitation:
    """Multisine plus bias over ``duration`` seconds (``tau`` from 0 to ``duration``)."""

    def __init__(self, duration: float, rms: float, omega_min: float, omega_max: float, n: int,
                 seed: int, bias_amplitude: float, bias_period: float, taper: float):
        check(math.isfinite(duration) and duration >= 0, "commissioning_time", duration, "must be >= 0")
        check(math.isfinite(rms) and rms >= 0, "excitation_rms", rms, "must be >= 0")
        check(0 < omega_min <= omega_max and math.isfinite(omega_max), "excitation_omega",
              (omega_min, omega_max), "needs 0 < omega_min <= omega_max")
        check_count("excitation_n", n)
        check_count("excitation_seed", seed)
        check(math.isfinite(bias_amplitude), "bias_amplitude", bias_amplitude, "must be finite")
        check(math.isfinite(bias_period) and bias_period > 0, "bias_period", bias_period, "must be > 0")
        check(math.isfinite(taper) and taper >= 0, "excitation_taper", taper, "must be >= 0")
        self.duration, self.bias_amplitude, self.bias_period = duration, bias_amplitude, bias_period
        self.taper = min(taper, duration / 2.0)
        self.omega = np.geomspace(omega_min, omega_max, n)
        self.phase = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, n)
        self.amplitude = rms * math.sqrt(2.0 / n)
        self.bound = self.amplitude * n + abs(bias_amplitude)

    def __call__(self, tau: float) -> float:
        """Excitation torque at ``tau`` seconds after the start of commissioning."""
        w = 1.0
        if self.taper > 0.0:
            edge = min(tau, self.duration - tau)
            if edge < self.taper:
                w = 0.5 - 0.5 * math.cos(math.pi * max(edge, 0.0) / self.taper)
        multisine = self.amplitude * float(np.sin(self.omega * tau + self.phase).sum())
        bias = self.bias_amplitude * math.sin(2.0 * math.pi * tau / self.bias_period)
        return w * multisine + bias


# ---- adaptive commissioning -------------------------------------------------------------------
# Layout of the commissioning state (ControllerState.comm), one float vector.
(C_STAGE, C_K1, C_UHOLD, C_Y0, C_YSUM, C_NSUM, C_B, C_A, C_PHI0, C_WB, C_K2, C_SCALE,
 C_KGUARD, C_YPEAK, C_BSCALE, C_KBGUARD, C_HPEAK, C_ERROR, C_ERRVAL,
 C_Y1, C_Y2, C_Y3, C_D3SUM, C_D3N, C_QMIN) = range(25)
COMM_SIZE = 25
ERR_NONE, ERR_NOT_MOVED, ERR_TOO_SHORT, ERR_NO_SIGNAL = 0, 1, 2, 3
STAGE_PROBE, STAGE_HOLD, STAGE_EXCITE, STAGE_SETTLE, STAGE_FIXED = 0, 1, 2, 3, 4


# [rad/s] multisine lines of the adaptive excitation above it rise in amplitude with their
# frequency (AdaptiveExcitation); measured in docs/design.md row 20
RISE_OMEGA = 4.3


class AdaptiveExcitation:
    """Commissioning whose excitation follows from what it measures (no plant knowledge).

    An arm hanging under gravity with a gear (the flexible joint, any pendulum-like axis) holds a
    constant torque ``u`` at ``gamma (sin y - sin y_0)``, where ``gamma`` (the gravity torque over
    the gear ratio, N.m) is unknown and differs by an order of magnitude between arms. A fixed bias
    that swings one arm over +-1 rad takes a lighter one over the top. So commissioning runs in
    stages (``tau`` from the start of commissioning, ``y`` the measurement)::

        probe   u = u_0 2^(tau / tau_d) (capped at probe_u_max) until |y - y_0| >= probe_y
                (or the same ``lookahead`` seconds ahead at the observer's rate estimate)
        hold    u held for probe_hold, and on until y no longer moves outward (at most 4x);
                gamma_hat = u / (sin(y_h) - sin y_0), y_h the mean of the hold's mean and peak
        excite  u = s(tau) [w(tau) A sum_j r_j sin(omega_j tau + phi_j) + B sin(phi_0 + omega_b (tau - tau_2))]
                with A = rms_ratio |gamma_hat| sqrt(2/n), B = gamma_hat sin(bias_angle),
                r_j = max(1, omega_j / RISE_OMEGA) (module constant: the lines rise with frequency),
                sin(phi_0) = u_hold / B (continuous at tau_2), omega_b chosen so that the bias
                ends at zero at the end of the excitation (one full swing to -B and back)
        settle  u = 0

    A sample of the probe or the hold that the FMU bridges (a communication step of several sample
    periods: open loop, y interpolated between communication points) is no measurement of the
    arm's response: commissioning then runs the ``fallback`` (fixed) excitation to its end
    (stage ``fixed``) instead of concluding anything from it. A measurement that has not changed
    once since commissioning started, under the probe's largest torque, is a stuck or unconnected
    sensor, and is said to be one.

    ``s(tau)`` is a guard: each time ``|y|``, or its value ``lookahead`` seconds ahead at the
    observer's estimate of its rate, exceeds ``guard`` y_max (at most every ``guard_interval``),
    the excitation's scale is multiplied by ``guard_factor``; below it the scale recovers
    towards 1 with the time constant ``recover`` (0: never). ``|y| > y_max``
    stops commissioning with an error saying so (the arm is lighter or less damped than the
    excitation can keep within the bound); so does an arm that the probe's largest torque hardly
    moves.

    The multisine lines above ``RISE_OMEGA`` carry a torque proportional to their frequency: the
    arm's motion falls at least as ``1 / omega^2`` with frequency, and the high lines are what
    identifies the input gain beta apart from the damping term of alpha (docs/design.md row 20); the
    motion they add is small, the low lines (which move the arm) are as before.

    The multisine frequencies, phases and taper are those of :class:`Excitation`. All times are in
    seconds and converted with the sample period ``T``. The evolving part lives in the controller
    state (``comm``, layout ``C_*``); this object holds only constants.
    """

    def __init__(self, T: float, n_excite: int, y_max: float, probe_y: float, probe_u0: float,
                 probe_doubling: float, probe_u_max: float, probe_hold: float, bias_angle: float,
                 rms_ratio: float, omega_min: float, omega_max: float, n: int, seed: int,
                 taper: float, guard: float, guard_factor: float, guard_interval: float,
                 lookahead: float, recover: float, fallback: Excitation):
        check(math.isfinite(y_max) and y_max > 0, "y_max", y_max, "must be > 0 and finite")
        check(math.isfinite(probe_y) and 0 < probe_y < y_max, "probe_y", probe_y,
              f"must lie in (0, y_max={y_max})")
        check(math.isfinite(probe_u0) and probe_u0 > 0, "probe_u0", probe_u0, "must be > 0")
        check(math.isfinite(probe_u_max) and probe_u_max >= probe_u0, "probe_u_max", probe_u_max,
              f"must be finite and >= probe_u0={probe_u0}")
        check(math.isfinite(probe_doubling) and probe_doubling > 0, "probe_doubling",
              probe_doubling, "must be > 0 (seconds per doubling of the probe torque)")
        check(math.isfinite(probe_hold) and probe_hold >= T, "probe_hold", probe_hold,
              f"must be >= the sample period T={T}")
        check(math.isfinite(bias_angle) and 0 <= bias_angle < math.pi / 2, "bias_angle",
              bias_angle, "must lie in [0, pi/2) rad")
        check(math.isfinite(rms_ratio) and rms_ratio >= 0, "excitation_rms_ratio", rms_ratio,
              "must be >= 0")
        check(0 < omega_min <= omega_max and math.isfinite(omega_max), "excitation_omega",
              (omega_min, omega_max), "needs 0 < omega_min <= omega_max")
        check(isinstance(n, int) and n >= 1, "excitation_n", n, "must be an integer >= 1")
        check(math.isfinite(taper) and taper >= 0, "excitation_taper", taper, "must be >= 0")
        check(math.isfinite(guard) and 0 < guard <= 1, "guard", guard, "must lie in (0, 1]")
        check(math.isfinite(guard_factor) and 0 < guard_factor <= 1, "guard_factor",
              guard_factor, "must lie in (0, 1]")
        check(math.isfinite(guard_interval) and guard_interval >= 0, "guard_interval",
              guard_interval, "must be >= 0")
        check(math.isfinite(lookahead) and lookahead >= 0, "guard_lookahead", lookahead,
              "must be >= 0")
        check(math.isfinite(recover) and recover >= 0, "guard_recover", recover,
              "must be >= 0 (0: the scale never recovers)")
        self.T, self.n_excite, self.y_max = T, n_excite, y_max
        self.fallback = fallback
        self.probe_y, self.probe_u0, self.probe_u_max = probe_y, probe_u0, probe_u_max
        self.probe_rate = math.log(2.0) / probe_doubling
        self.n_hold = max(1, int(round(probe_hold / T)))
        self.sin_bias = math.sin(bias_angle)
        self.rms_ratio = rms_ratio
        self.omega = np.geomspace(omega_min, omega_max, n)
        self.phase = np.random.default_rng(seed).uniform(0.0, 2.0 * math.pi, n)
        self.unit = math.sqrt(2.0 / n)
        self.rise = np.maximum(1.0, self.omega / RISE_OMEGA)
        self.taper = taper
        self.guard_y = guard * y_max
        self.guard_factor = guard_factor
        self.n_guard = int(round(guard_interval / T))
        self.n_min_excite = int(round(1.0 / T))          # at least 1 s of excitation
        self.lookahead = lookahead
        self.settle_rate = 0.1                           # [rad/s] the hold ends below it
        self.recover = math.exp(min(T / recover, 50.0)) if recover > 0 else 1.0

    @staticmethod
    def initial() -> np.ndarray:
        c = np.zeros(COMM_SIZE)
        c[C_SCALE] = c[C_BSCALE] = 1.0
        c[C_KGUARD] = c[C_KBGUARD] = -1e9
        c[C_QMIN] = math.inf
        return c

    def __call__(self, c: np.ndarray, k: int, y: float, ydot: float = 0.0,
                 bridged: bool = False) -> float:
        """The excitation of sample ``k`` for the measurement ``y`` (and the observer's estimate
        ``ydot`` of its rate, for the guard); advances ``c`` in place. Whether it raises depends on
        ``c``, ``k`` and ``y`` only. ``bridged``: ``y`` is interpolated, not measured.

        Raises
        ------
        ControllerError
            ``|y|`` beyond ``y_max``, or an arm that the probe cannot move or cannot finish with.
        """
        T = self.T
        if c[C_ERROR] == ERR_NOT_MOVED:
            raise ControllerError(
                f"commissioning: under the probe's largest torque {c[C_UHOLD]:.3g} N.m the "
                f"output moved {c[C_ERRVAL]:.3g} rad only (probe_y={self.probe_y:g} rad): the "
                "arm is heavier or stiffer than commissioning can move; raise probe_u_max")
        if c[C_ERROR] == ERR_TOO_SHORT:
            raise ControllerError(
                f"commissioning: the gain probe took {c[C_K2] * T:.2f} s, leaving "
                f"{c[C_ERRVAL]:.2f} s of excitation (at least 1 s is needed); lengthen "
                "commissioning_time or speed up the probe (probe_doubling)")
        if c[C_ERROR] == ERR_NO_SIGNAL:
            raise ControllerError(
                f"commissioning: measurement y stuck at {float(c[C_Y0])!r}: it has not changed once "
                f"since commissioning started, while the gain probe drove u up to "
                f"{c[C_UHOLD]:.3g} N.m: no sensor is connected to y, or it is stuck")
        if not abs(y) <= self.y_max:
            raise ControllerError(
                f"commissioning stopped at t={k * T:.2f} s after its start: |y|={abs(y):.3g} rad "
                f"left the bound y_max={self.y_max:g} rad (stage {_STAGES[int(c[C_STAGE])]}, "
                f"gain estimate {c[C_B] / self.sin_bias if self.sin_bias else math.nan:.3g} "
                "N.m): this arm responds more strongly or is less damped than the excitation can "
                "keep within the bound; lower bias_angle or excitation_rms_ratio, or raise y_max")
        c[C_YPEAK] = max(c[C_YPEAK], abs(y))
        if k == 0:
            c[C_Y0] = y
        stage = int(c[C_STAGE])
        if bridged and stage <= STAGE_HOLD:
            c[C_STAGE] = stage = STAGE_FIXED        # open loop: nothing to conclude from
        if stage == STAGE_FIXED:
            return self.fallback(k * T) if k < self.n_excite else 0.0
        self._noise(c, k, y, stage)
        if k >= self.n_excite:
            if stage < STAGE_EXCITE:
                raise ControllerError(
                    f"commissioning: the excitation time ({self.n_excite * T:g} s) ended during "
                    f"the gain probe (stage {_STAGES[stage]}); lengthen commissioning_time")
            c[C_STAGE] = STAGE_SETTLE
            return 0.0
        if stage == STAGE_PROBE:
            u = min(self.probe_u0 * math.exp(min(self.probe_rate * k * T, 700.0)), self.probe_u_max)
            ahead = self.lookahead * ydot if math.isfinite(ydot) else 0.0
            moved = max(abs(y - c[C_Y0]), abs(y + ahead - c[C_Y0])) >= self.probe_y
            if moved or u >= self.probe_u_max:
                c[C_STAGE], c[C_K1], c[C_UHOLD] = STAGE_HOLD, k, u
                c[C_YSUM] = c[C_NSUM] = 0.0
            return u
        dev = y - c[C_Y0]
        if stage <= STAGE_HOLD and abs(dev) > abs(c[C_HPEAK]):
            c[C_HPEAK] = dev
        if stage == STAGE_HOLD:
            c[C_YSUM] += y
            c[C_NSUM] += 1.0
            u = c[C_UHOLD]
            held = k - c[C_K1]
            outward = ydot * math.copysign(1.0, dev) if math.isfinite(ydot) else 0.0
            if held >= self.n_hold and (outward <= self.settle_rate or held >= 4 * self.n_hold):
                self._design(c, k)
            return u
        # excitation
        tau = (k - c[C_K2]) * T
        dur = (self.n_excite - c[C_K2]) * T
        y_ahead = y + self.lookahead * ydot if math.isfinite(ydot) else y
        if max(abs(y), abs(y_ahead)) > self.guard_y:
            if k - c[C_KGUARD] >= self.n_guard:
                c[C_SCALE] *= self.guard_factor
                c[C_KGUARD] = k
        elif self.recover > 1.0:
            c[C_SCALE] = min(1.0, c[C_SCALE] * self.recover)
        if abs(y) > self.guard_y and k - c[C_KBGUARD] >= self.n_guard:
            c[C_BSCALE] *= self.guard_factor          # the bias itself is too strong
            c[C_KBGUARD] = k
        w = 1.0
        if self.taper > 0.0:
            edge = min(tau, dur - tau)
            tp = min(self.taper, dur / 2.0)
            if edge < tp:
                w = 0.5 - 0.5 * math.cos(math.pi * max(edge, 0.0) / tp)
        multisine = c[C_A] * float((self.rise * np.sin(self.omega * (k * T) + self.phase)).sum())
        bias = c[C_B] * math.sin(c[C_PHI0] + c[C_WB] * tau)
        return c[C_SCALE] * w * multisine + c[C_BSCALE] * bias

    @staticmethod
    def _noise(c: np.ndarray, k: int, y: float, stage: int) -> None:
        """Measurement-noise statistics: the third difference of y while the probe barely moves
        the arm (white noise of std s gives E d3^2 = 20 s^2; the motion adds T^3 y'''), and the
        smallest non-zero change of y over the commissioning (an encoder's count)."""
        if k >= 1:
            dy = abs(y - c[C_Y1])
            if dy > 0.0:
                c[C_QMIN] = min(c[C_QMIN], dy)
        if k >= 3 and stage == STAGE_PROBE:
            d3 = y - 3.0 * c[C_Y1] + 3.0 * c[C_Y2] - c[C_Y3]
            c[C_D3SUM] += d3 * d3
            c[C_D3N] += 1.0
        c[C_Y3], c[C_Y2], c[C_Y1] = c[C_Y2], c[C_Y1], y

    @staticmethod
    def noise_std(c: np.ndarray) -> float:
        """Estimated std of the measurement noise [rad] (white part and quantisation); 0 when
        nothing was measured."""
        white = math.sqrt(c[C_D3SUM] / (20.0 * c[C_D3N])) if c[C_D3N] > 0 else 0.0
        q = c[C_QMIN] if math.isfinite(c[C_QMIN]) else 0.0
        return max(white, q / math.sqrt(12.0))      # the third difference sees a count too

    def _design(self, c: np.ndarray, k: int) -> None:
        """End of the hold: the gain estimate, then the excitation's amplitudes."""
        T = self.T
        y0 = c[C_Y0]
        moved = 0.5 * (c[C_YSUM] / c[C_NSUM] - y0 + c[C_HPEAK])   # mean and peak of the hold
        if abs(moved) < 0.25 * self.probe_y:
            # raised at the next sample
            still = not math.isfinite(c[C_QMIN])         # y has not changed once
            c[C_ERROR], c[C_ERRVAL] = (ERR_NO_SIGNAL if still else ERR_NOT_MOVED), moved
            return
        gain = c[C_UHOLD] / (math.sin(y0 + moved) - math.sin(y0))
        B = gain * self.sin_bias
        c[C_B] = B
        c[C_A] = self.rms_ratio * abs(gain) * self.unit
        c[C_PHI0] = math.asin(min(1.0, max(-1.0, c[C_UHOLD] / B))) if B else 0.0
        c[C_K2] = k + 1
        left = self.n_excite - (k + 1)
        if left < self.n_min_excite:
            c[C_ERROR], c[C_ERRVAL] = ERR_TOO_SHORT, max(left, 0) * T
            return
        c[C_WB] = (2.0 * math.pi - c[C_PHI0]) / (left * T)
        c[C_STAGE] = STAGE_EXCITE


_STAGES = ("probe", "hold", "excite", "settle", "fixed")
