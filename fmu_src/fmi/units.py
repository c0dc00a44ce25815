"""The units of the project's FMUs: SI base-unit exponents of each (FMI 2.0 section 2.2.2),
written into every modelDescription's UnitDefinitions."""
from __future__ import annotations

__all__ = ["UNITS"]

# SI base-unit exponents of every unit the project's FMUs use (FMI 2.0 section 2.2.2).
UNITS: dict[str, dict[str, int]] = {
    "s": {"s": 1},
    "1/s": {"s": -1},
    "1/s2": {"s": -2},
    "m": {"m": 1},
    "kg": {"kg": 1},
    "kg.m2": {"kg": 1, "m": 2},
    "m/s2": {"m": 1, "s": -2},
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "rad/s3": {"rad": 1, "s": -3},
    "rad/s4": {"rad": 1, "s": -4},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
    "rad/(N.m.s2)": {"rad": 1, "kg": -1, "m": -2},
    "rad/(N.m.s4)": {"rad": 1, "kg": -1, "m": -2, "s": -2},
}
