"""How many RK4 sub-steps a plant takes for a communication step: ``substeps`` per 0.01 s.

Shared by the plant FMUs (plant_model.plant_slave) and the in-process simulator (cosim.simulate), so
that both integrate a step of any length alike.
"""
from __future__ import annotations

import math

__all__ = ["SUBSTEP_PERIOD", "substeps_for"]

SUBSTEP_PERIOD = 0.01     # [s] the parameter ``substeps`` counts RK4 sub-steps per this much time
_MAX_SUBSTEPS = 2**31 - 1


def substeps_for(h: float, substeps: int) -> int:
    """RK4 sub-steps for a communication step ``h``: ``substeps`` per 0.01 s, at least one.

    ``n = h substeps / 0.01 s``, rounded up unless it is a whole number to a relative 1e-9, so
    every sub-step ``h / n`` is at most ``0.01 s / substeps``: any communication step is integrated
    with sub-steps of bounded size. At ``h = 0.01`` s it is ``substeps`` (the sub-step
    ``h / substeps`` of before); at ``h = 0.01 / j`` the sub-steps are those of the 0.01 s step, so
    the states at multiples of 0.01 s are the same bits.

    Raises
    ------
    ValueError
        When ``h`` would need more than 2^31 - 1 sub-steps.
    """
    n = h * substeps / SUBSTEP_PERIOD
    r = round(n)
    if r >= 1 and abs(n - r) <= 1e-9 * r:
        count = int(r)
    else:
        count = max(1, math.ceil(n))
    if count > _MAX_SUBSTEPS:
        raise ValueError(f"communication step h={h!r}: needs {count} RK4 sub-steps of at most "
                         f"{SUBSTEP_PERIOD / substeps!r} s (substeps={substeps} per 0.01 s); "
                         f"at most {_MAX_SUBSTEPS} are possible")
    return count
