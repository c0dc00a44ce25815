"""The kernel-against-numpy-path comparison of one controller sample, shared by the tests that
make it (tests/core/test_kernel_exact.py, tests/reliability/test_parameters_hypothesis.py).

The bound: both paths compute the same real numbers and differ by the rounding of sums taken in
another order, so their difference is bounded by the effect of perturbing what the step starts
from by a few eps. A third step, of the numpy path from the state and y changed by 4 eps relative
entry by entry (:func:`perturbed`), measures that effect; the kernel is allowed 16 times it plus
1e-12 of each quantity's scale (:func:`atol`).
"""
from __future__ import annotations

import numpy as np

from fmu_src.core.errors import ControllerError

__all__ = ["EPS", "STATE_ARRAYS", "perturbed", "three_steps", "atol"]

EPS = np.finfo(float).eps
# the state's real arrays compared (theta and P: of the one identified equation)
STATE_ARRAYS = ("xe", "wy", "wu", "wr", "K", "mem", "xi", "diag", "theta", "P")


def perturbed(state, rng):
    """``state`` with every real array changed by 4 eps relative, entry by entry (random signs);
    P scaled on both sides, so that it stays symmetric."""
    probe = state.copy()
    for a in (probe.xe, probe.wy, probe.wu, probe.wr, probe.K, probe.xi, probe.theta[0]):
        a *= 1 + 4 * EPS * rng.choice([-1.0, 1.0], a.shape)
    d = 1 + 4 * EPS * rng.choice([-1.0, 1.0], probe.P[0].shape[0])
    probe.P[0][:] = d[:, None] * probe.P[0] * d[None, :]
    return probe


def three_steps(fast, ref, state, y, probe):
    """One sample of ``fast`` (the kernel) and of ``ref`` (the numpy path) from copies of
    ``state``, and of ``ref`` from ``probe`` with y changed by 4 eps: the three states after it
    and the three u (or the ControllerError each raised)."""
    states, us = [state.copy(), state.copy(), probe], []
    for ctrl, s, y_in in ((fast, states[0], y), (ref, states[1], y),
                          (ref, states[2], y * (1 + 4 * EPS))):
        try:
            us.append(ctrl.step(s, y_in))
        except ControllerError as exc:
            us.append(exc)
    return states, us


def atol(b, c, finite, probed=True):
    """The tolerance of an array of the kernel's state against the numpy path's ``b``: 1e-12 of
    its largest finite entry, plus 16 times the perturbed step's ``c`` distance from ``b`` where
    that step ran (``probed``) and is finite."""
    tol = 1e-12 * max(1.0, np.max(np.abs(b[finite])))
    if probed and c.shape == b.shape and np.isfinite(c[finite]).all():
        tol += 16 * np.max(np.abs(c[finite] - b[finite]))
    return tol
