"""Bounds of every size and count of the controller's configuration, each with its reason.

One table, :data:`BOUNDS`, used by the validation of the configuration (:mod:`.configs`,
:mod:`.structure`, :mod:`.anfis`, :mod:`.backstepping`, :mod:`.reference`, ...) and by the FMU's
model description (``min``/``max`` of its Integer parameters), so that a value out of range is
refused by name, with its bound and the reason, before anything is allocated or computed: a
reference filter of order 10^5 would otherwise ask for a 10^5 x 10^5 matrix exponential.

These are the bounds of the design. The compiled kernel has its own capacities (its fixed buffers,
declared in ``_kernel.c`` and read from the library by :mod:`.kernel`); a configuration within these
bounds but beyond the kernel's capacities runs the numpy path.
"""
from __future__ import annotations

from dataclasses import dataclass

from .errors import ConfigError, check

__all__ = ["Bound", "BOUNDS", "check_count", "check_size"]


@dataclass(frozen=True)
class Bound:
    """Integer range ``[lo, hi]`` of a count, and why it ends at ``hi``."""

    lo: int
    hi: int
    reason: str

    @property
    def rule(self) -> str:
        return f"must be an integer in [{self.lo}, {self.hi}] ({self.reason})"


BOUNDS: dict[str, Bound] = {
    "m": Bound(2, 15, "the observer holds m + 1 states with sigma_hat, at most 16, and scales its "
                      "gains by eta^-m, which leaves no precision in a double beyond that"),
    "ref_order": Bound(1, 16, "y_d and its m <= 15 derivatives need no higher order, and the "
                              "filter's companion coefficients C(n, j) p^(n-j) make higher orders "
                              "ill-conditioned"),
    "vsc_weights": Bound(1, 16, "with constant weights the VSC term is one gain times "
                                "sum(K_j w_j); the paper's vector has 4 entries"),
    "rules": Bound(1, 256, "rules per network: a grid of 4 inputs with 4 functions each; every "
                           "sample evaluates every rule"),
    "memberships": Bound(1, 256, "membership functions of one network, over all its inputs"),
    "premises": Bound(0, 15, "premise inputs of one network: one per state at most (m <= 15)"),
    "consequent_signals": Bound(0, 15, "consequent signals of one network: one per state at "
                                       "most (m <= 15)"),
    "parameters": Bound(1, 256, "consequent parameters of one identified equation: the RLS "
                                "covariance is n x n, updated and eigenvalue-clipped (O(n^3)) "
                                "every sample, tens of milliseconds at 256"),
    "observer_substeps": Bound(1, 1000, "RK4 sub-steps of the observer per sample, 4 model "
                                        "evaluations each; more add no accuracy and cannot run "
                                        "in real time"),
    "max_missing": Bound(0, 100_000, "consecutive missing samples bridged open loop on the "
                                     "identified model (1000 s at T = 0.01 s)"),
    "id_recover": Bound(0, 100_000, "samples without identification after a sensor fault "
                                    "(1000 s at T = 0.01 s)"),
    "excitation_n": Bound(1, 1000, "multisine frequencies, all summed every sample"),
    "excitation_seed": Bound(0, 2**31 - 1, "an FMI Integer is 32-bit"),
}


def check_count(name: str, value, bound: str | None = None) -> None:
    """Refuse ``value`` unless it is an ``int`` (not a bool) within ``BOUNDS[bound or name]``.

    Raises
    ------
    ConfigError
        ``"<name>=<value>: must be an integer in [lo, hi] (reason)"``.
    """
    b = BOUNDS[bound or name]
    ok = isinstance(value, int) and not isinstance(value, bool) and b.lo <= value <= b.hi
    check(ok, name, value, b.rule)


def check_size(name: str, count: int, bound: str) -> None:
    """Refuse a structure whose ``count`` of ``bound`` (rules, weights, ...) is outside its range.

    Raises
    ------
    ConfigError
        ``"<name> has <count> <bound>: must have between lo and hi (reason)"``.
    """
    b = BOUNDS[bound]
    if not b.lo <= count <= b.hi:
        raise ConfigError(f"{name} has {count} {bound.replace('_', ' ')}: must have between "
                          f"{b.lo} and {b.hi} ({b.reason})")
