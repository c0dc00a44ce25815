"""The plant class (1) of the paper: what the controller knows and what it identifies.

Class (1)::

    x_i' = f_i(x) + g_i(x) x_{i+1},   1 <= i <= m-1
    x_m' = f_m(x) + g_m(x) u
    y    = x_1

A :class:`PlantStructure` states the order ``m`` and, for every ``f_i`` and ``g_i``, whether it is
known (a constant; the paper's ``f1 = f3 = 0``, ``g1 = g3 = 1``) or identified by an ANFIS (2) whose
inputs (the signals it depends on) are part of its :class:`~fmu_src.core.anfis.AnfisSpec`. Identified
``g_i`` carry bounds (Assumption 4 and the projection of the identifier) and a non-zero prior.

Strict-feedback consistency: ``f_i, g_i`` may depend on ``x_1 .. x_i`` only (``f_m, g_m`` on all
states), and an identified ``g_i`` needs bounds that exclude zero. The paper lets every function depend
on all states (which breaks the backstepping recursion: ``x_(i+1)d`` would depend on ``x_(i+1)``) and
starts ``g_hat`` at zero; both are accepted only with ``as_printed=True``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .anfis import AnfisSpec
from .errors import ConfigError, check
from .limits import check_count, check_size

__all__ = ["Known", "Identified", "PlantStructure"]


@dataclass(frozen=True)
class Known:
    """A known constant function value."""

    value: float

    def __post_init__(self):
        check(math.isfinite(self.value), "known value", self.value, "must be finite")


@dataclass(frozen=True)
class Identified:
    """A function identified online by an ANFIS.

    Parameters
    ----------
    anfis : AnfisSpec
    prior : float
        Initial value of the function (every rule's constant consequent starts so that the network
        outputs ``prior``; other consequents start at 0). Must lie within the bounds.
    lower, upper : float
        Bounds on the function value (``-inf``/``inf`` for none). For order-0 networks they bound
        every rule's consequent, hence the output; for order-1 networks they bound the output used
        by the controller.
    """

    anfis: AnfisSpec
    prior: float = 0.0
    lower: float = -math.inf
    upper: float = math.inf

    def __post_init__(self):
        check(math.isfinite(self.prior), "prior", self.prior, "must be finite")
        check(self.lower < self.upper, "bounds", (self.lower, self.upper), "need lower < upper")
        check(self.lower <= self.prior <= self.upper, "prior", self.prior,
              f"must lie within the bounds [{self.lower}, {self.upper}]")


@dataclass(frozen=True)
class PlantStructure:
    """Order, known and identified functions of class (1).

    Parameters
    ----------
    m : int
        Order (>= 2).
    f, g : tuple of Known or Identified, length m
        ``f[i-1]`` is ``f_i``.
    as_printed : bool
        Accept identified ``f_i, g_i`` (i < m) that read ``x_(i+1) .. x_m`` and identified ``g_i``
        without sign bounds, as the paper prints them (reproduction only).
    names : tuple of str
        Optional names of the states for messages and plots.
    """

    m: int
    f: tuple
    g: tuple
    as_printed: bool = False
    names: tuple[str, ...] = ()

    def __post_init__(self):
        check_count("m", self.m)
        check(len(self.f) == self.m, "f", len(self.f), f"needs one entry per state (m={self.m})")
        check(len(self.g) == self.m, "g", len(self.g), f"needs one entry per state (m={self.m})")
        for kind, funcs in (("f", self.f), ("g", self.g)):
            for i, fn in enumerate(funcs, 1):
                if not isinstance(fn, (Known, Identified)):
                    raise ConfigError(f"{kind}{i}={fn!r}: must be Known(value) or Identified(anfis)"
                                      " -- every function of class (1) is either known or identified")
                if kind == "g" and isinstance(fn, Known):
                    check(fn.value != 0.0, f"g{i}", fn.value,
                          "a known g_i must be non-zero (class (1) needs g_i != 0 to be controllable)")
                if kind == "g" and isinstance(fn, Identified) and not self.as_printed:
                    check(fn.lower >= 0.0 or fn.upper <= 0.0, f"g{i} bounds", (fn.lower, fn.upper),
                          "must not contain 0: the control law divides by g_hat")
                    check(math.isfinite(fn.lower) or math.isfinite(fn.upper), f"g{i} bounds",
                          (fn.lower, fn.upper),
                          "an identified g_i needs a known bound of its sign (Assumption 4)")
                if isinstance(fn, Identified):
                    for s in fn.anfis.signals:
                        check(1 <= s <= self.m, f"{kind}{i} input", f"x{s}",
                              f"must be one of x1..x{self.m}")
                        if not self.as_printed and i < self.m:
                            check(s <= i, f"{kind}{i} input", f"x{s}",
                                  f"strict-feedback form lets {kind}{i} depend on x1..x{i} only")
        if self.names:
            check(len(self.names) == self.m, "names", self.names, "needs one name per state")
        for i in range(1, self.m + 1):
            nets = [fn.anfis for fn in (self.f[i - 1], self.g[i - 1]) if isinstance(fn, Identified)]
            if nets:
                check_size(f"equation {i} (f{i}, g{i})", sum(a.n_params for a in nets),
                           "parameters")

    def is_known_chain(self) -> bool:
        """True when every ``f_i, g_i`` with ``i < m`` is a known constant (normal-form-like chain).

        Then the map from output derivatives to states is affine and constant, the observer's
        Jacobian of H_hat is constant, and the virtual controls have analytic derivatives.
        """
        return all(isinstance(self.f[i], Known) and isinstance(self.g[i], Known)
                   for i in range(self.m - 1))

    def identified(self) -> list[tuple[str, int]]:
        """``[("f", i), ("g", i), ...]`` of the identified functions (1-based ``i``)."""
        out = []
        for i in range(1, self.m + 1):
            for kind in ("f", "g"):
                if isinstance(getattr(self, kind)[i - 1], Identified):
                    out.append((kind, i))
        return out
