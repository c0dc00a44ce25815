"""Sensor faults injected on a connection of a scenario (FMPy engine): the evolving part of each
:class:`cosim.scenarios.faults.SensorFault` during one run.

The table form and each field's meaning are in :mod:`cosim.scenarios.faults`.
"""
from __future__ import annotations

import math

import numpy as np

from ..scenarios.faults import SensorFault

__all__ = ["FaultState"]

_EPS = 1e-9


class FaultState:
    """The evolving part of a fault during one run (noise generator, frozen value)."""

    def __init__(self, fault: SensorFault, step: float):
        self.fault = fault
        self.rng = np.random.default_rng(fault.seed)
        self.step = step
        self.held = None

    def apply(self, value: float, t: float) -> float:
        """The value delivered at time ``t`` for the true ``value``."""
        f = self.fault
        if f.noise_std:
            value = value + f.noise_std * float(self.rng.standard_normal())
        if f.quantization:                 # an encoder reads the (noisy) angle
            q = 2.0 * math.pi / f.quantization
            value = q * math.floor(value / q + 0.5)
        if f.freeze is not None:
            t0, dur = f.freeze
            if t0 - _EPS <= t < t0 + dur - _EPS:
                if self.held is None:
                    self.held = value
                value = self.held
        for t0, n in f.dropouts:
            if t0 - _EPS <= t < t0 + n * self.step - _EPS:
                return math.nan
        return value
