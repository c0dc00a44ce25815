"""Classical fourth-order Runge-Kutta, one step, written once for every Python integrator of the
project: the observer (12), the identified system (4), both plants and the PID tuning's batch of
plants. Its compiled twin is ``rk4.h`` (the kernel and the plants' C steps), with the same
operations in the same order, so that the two agree bit for bit.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

__all__ = ["rk4_step"]


def rk4_step(f: Callable[[float, np.ndarray], np.ndarray], x: np.ndarray, dt: float) -> np.ndarray:
    """One classical RK4 step of ``x' = f(c, x)`` over ``dt``; returns the new state.

    ``c`` is the stage's node as a fraction of the step (0, 1/2, 1/2, 1): an integrand whose
    inputs vary over the step (the observer's interpolated ``y``) reads them there. ``x`` may be
    of any shape ``f`` accepts (a state, or a batch of states as columns). The arithmetic is
    ``k2 = f(1/2, x + (dt/2) k1)``, ``k3 = f(1/2, x + (dt/2) k2)``, ``k4 = f(1, x + dt k3)``,
    ``x + (dt/6) (((k1 + 2 k2) + 2 k3) + k4)``, as ``rk4.h`` does it.
    """
    half = 0.5 * dt
    k1 = f(0.0, x)
    k2 = f(0.5, x + half * k1)
    k3 = f(0.5, x + half * k2)
    k4 = f(1.0, x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
