"""Sensor faults injected on a connection of a scenario (FMPy engine).

A scenario's ``[[faults]]`` tables each name a connection and what happens to the values it carries
at the communication points (applied in this order)::

    [[faults]]
    connection = "plant.y -> controller.y"
    noise_std = 1e-3              # white Gaussian noise [same unit as the signal]
    seed = 1                      # of the noise (deterministic runs)
    quantization = 4096           # an encoder of 4096 counts per revolution (2 pi rad), after
                                  # the noise
    freeze = [20.0, 0.5]          # from t = 20 s the value stays at its last value for 0.5 s
    dropouts = [[12.0, 1], [18.0, 10]]   # NaN for 1 sample at 12 s, for 10 samples from 18 s

The measured value the destination receives is what the recorder sees as its input column.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SensorFault", "FaultState", "FAULT_KEYS"]

FAULT_KEYS = {"connection", "noise_std", "seed", "quantization", "dropouts", "freeze"}
_EPS = 1e-9


@dataclass(frozen=True)
class SensorFault:
    """What happens to one connection's values (validated by :func:`cosim.scenario.parse`)."""

    src: tuple[str, str]
    dst: tuple[str, str]
    noise_std: float = 0.0
    seed: int = 0
    quantization: int = 0
    dropouts: tuple[tuple[float, int], ...] = ()
    freeze: tuple[float, float] | None = None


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
