"""A scenario's sensor faults: what happens to the values of one connection (applied by the
FMPy engine, :class:`cosim.engine.faults.FaultState`).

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

from dataclasses import dataclass

__all__ = ["SensorFault"]


@dataclass(frozen=True)
class SensorFault:
    """What happens to one connection's values (read by
    :func:`cosim.scenarios.schema.parse_scenario`)."""

    src: tuple[str, str]
    dst: tuple[str, str]
    noise_std: float = 0.0
    seed: int = 0
    quantization: int = 0
    dropouts: tuple[tuple[float, int], ...] = ()
    freeze: tuple[float, float] | None = None
