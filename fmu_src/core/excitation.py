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

from .errors import check
from .limits import check_count

__all__ = ["Excitation"]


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
