"""Outputs of the controller (the FMU's output variables) read from its state: names in a fixed
order, and one gather per read.

A mixin of :class:`fmu_src.core.stack.Controller`.
"""
from __future__ import annotations

from operator import itemgetter
from typing import Callable

from .state import ControllerState

__all__ = ["Outputs"]


class Outputs:
    """The named outputs of a state. (mixin of ``Controller``)"""

    # Each output is read from a base row of the state: u, phase, t, y_i, sensor_ok, K_hat,
    # then x_hat (all n), then diag (y_d | z | x_d | f_hat | g_hat, see __init__), then the
    # constants of output_reader.
    _XE = 6

    def _output_positions(self) -> dict[str, int]:
        """``{output name: its position in the base row}``, in the outputs' fixed order."""
        m, XE = self.m, self._XE
        DG = XE + self.observer.n
        pos = {"u": 0, "y_d": DG, "phase": 1, "t": 2}
        for i in range(1, m + 1):
            pos[f"x_hat[{i}]"] = XE + i - 1
            pos[f"z[{i}]"] = DG + i
            if i >= 2:
                pos[f"x_d[{i}]"] = DG + m + i
        for kind, i in self.config.structure.identified():
            pos[f"{kind}_hat[{i}]"] = DG + (1 + 2 * m if kind == "f" else 1 + 3 * m) + i - 1
        pos["y_i"], pos["sensor_ok"] = 3, 4
        if self.config.extended:
            pos["sigma_hat"] = XE + m
        pos["K_hat"] = 5
        return pos

    def output_names(self) -> list[str]:
        """The controller's outputs (FMU output names), in a fixed order."""
        return list(self._output_positions())

    def known_outputs(self) -> dict[str, float]:
        """``{"f_hat[i]": value, "g_hat[i]": value}`` of the functions this configuration knows
        (not identified): their constant values."""
        s, known = self.config.structure, {}
        for i in range(1, self.m + 1):
            for kind, fn in (("f", s.f[i - 1]), ("g", s.g[i - 1])):
                value = getattr(fn, "value", None)
                if value is not None:
                    known[f"{kind}_hat[{i}]"] = float(value)
        return known

    def output_reader(self, names) -> Callable[[ControllerState], list]:
        """A function of the state giving the outputs ``names`` as a list of floats: one gather per
        read, no per-name Python call. A name of a function this configuration knows gives its
        known value (:meth:`known_outputs`); a name it does not have at all (another
        configuration's) gives 0.0."""
        n_comm, T = self.n_comm, self.config.T
        pos = self._output_positions()
        known = self.known_outputs()
        constants = sorted({known.get(name, 0.0) for name in names if name not in pos})
        first = self._XE + self.observer.n + self._diag_len   # constants follow the diag
        gather = [pos[name] if name in pos else first + constants.index(known.get(name, 0.0))
                  for name in names]

        # one C-level gather (itemgetter of two or more positions gives a tuple)
        pick = itemgetter(*gather) if len(gather) >= 2 else (lambda row: [row[i] for i in gather])

        def read(s: ControllerState) -> list:
            base = [s.u, float(s.phase), (s.k - 1 - n_comm) * T, s.xi.item(0), s.sensor_ok,
                    sum(map(abs, s.K.ravel().tolist()))]
            base += s.xe.tolist()
            base += s.diag.tolist()
            base += constants
            return list(pick(base))
        return read

    def outputs(self, state: ControllerState) -> dict[str, float]:
        """Named outputs after the last step (FMU output names)."""
        if self._all_outputs is None:          # built once: simulate() asks every sample
            names = self.output_names()
            self._all_outputs = (names, self.output_reader(names))
        names, read = self._all_outputs
        return dict(zip(names, read(state)))
