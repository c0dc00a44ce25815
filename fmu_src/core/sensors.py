"""Sensor checks of the controller's step: missing samples, a stuck sensor (repeated values while
y_d moves), and the bounds of the estimates (bounded internals).

A mixin of :class:`fmu_src.core.stack.Controller`: its methods read the controller's derived
constants (``config``, ``per_sample``, ``n_hist``, bounds) and change the state they are given.
"""
from __future__ import annotations

import numpy as np

from .configs import T_REF
from .errors import ControllerError
from .state import ControllerState

__all__ = ["SensorChecks"]


class SensorChecks:
    """Stuck-sensor, missing-sample and runaway checks of one step. (mixin of ``Controller``)"""

    def _max_missing_text(self) -> str:
        cfg = self.config
        if self.per_sample.max_missing == cfg.max_missing:
            return f"max_missing={cfg.max_missing}"
        return (f"max_missing={cfg.max_missing} per {T_REF} s, "
                f"{self.per_sample.max_missing} samples at T={cfg.T}")

    def _freeze_check(self, s: ControllerState, y: float) -> None:
        """Before anything learns from ``y``: count repeats of the same value.

        Repeated for ``stuck_time`` while y_d moved by more than ``stuck_motion``, the sensor is
        flagged stuck (``sensor_ok = 0``) and its samples are bridged on the model like missing
        ones (identification paused) until y changes again.
        """
        repeated = y == s.y_raw
        s.y_raw = y
        if not repeated:
            s.frozen = 0
            s.sensor_ok = 1.0
            return
        yd = float(s.diag[0])
        if s.frozen == 0:
            s.freeze_yd = yd
        s.frozen += 1
        row = s.hist[(s.frozen - 1) % self.n_hist]
        row[:-1] = s.xe
        row[-1] = s.u
        if (s.frozen * self.config.T >= self.config.stuck_time
                and abs(yd - s.freeze_yd) > self.config.stuck_motion):
            s.sensor_ok = 0.0

    def _undo_frozen(self, s: ControllerState, F, grad_F1) -> None:
        """The sensor was just flagged stuck: the observer took its repeated samples as
        measurements (a link that stopped dead). Go back to the observer state before the first
        of them (as far as the ring reaches) and bridge those samples on the model with the
        controls that were held, as if they had been missing."""
        f, h = s.frozen, self.n_hist
        j0 = max(1, f - h + 1)
        s.xe[:] = s.hist[(j0 - 1) % h][:-1]
        for j in range(j0, f):
            u_j = float(s.hist[(j - 1) % h][-1])
            self._advance_observer(s, s.y_prev, u_j, F, grad_F1, open_loop=True)

    def _sensor_check(self, s: ControllerState, y: float, yd: float, missing: bool) -> None:
        """``sensor_ok`` after the sample: 0 for a missing or stuck measurement."""
        if missing:
            s.sensor_ok = 0.0
        elif s.frozen == 0:
            s.sensor_ok = 1.0

    def _check_bounds(self, s: ControllerState) -> None:
        """Refuse to go on from a state whose estimates ran away (bounded internals).

        For a measurement that no plant of the class could produce (a sensor fault, a made-up
        signal) the controller's own loop -- observer, model, control law -- is not stable:
        without this its estimates grow without bound. Every estimate has a bound far beyond any
        plausible motion (``x_bound`` for ``x_hat_1``, times ``2/eta`` per derivative, the same
        again for ``sigma_hat``; ``u_bound`` for u): the first step from a state beyond one stops
        with an error naming it (the state is kept as it was).
        """
        xe, b = s.xe, self._x_bounds
        # element by element on Python floats, a plain loop (no generator): 0.7 us against
        # 1.5 us for all(<generator>) and 3.6 us for np.all(np.abs(xe) <= b) on these five
        # values, every sample (a NaN fails either way)
        for v, w in zip(xe.tolist(), self._x_bound_list):
            if not abs(v) <= w:
                break
        else:
            if abs(s.u) <= self.config.u_bound:
                return
        names = self._x_names
        for j in range(len(xe)):
            if not abs(xe[j]) <= b[j]:
                raise ControllerError(
                    f"the estimate {names[j]}={xe[j]:.4g} ran away (bound {b[j]:.3g}) at "
                    f"t={self.time(s) - self.config.T:.4f} s: the measurements are not those "
                    "of a plant the controller can follow (sensor fault, or a plant beyond "
                    "its class); x_hat=" + np.array2string(xe, precision=4))
        raise ControllerError(
            f"the control u={s.u:.4g} ran away (u_bound {self.config.u_bound:g}) at "
            f"t={self.time(s) - self.config.T:.4f} s: the measurements are not those of a "
            "plant the controller can follow (sensor fault, or a plant beyond its class)")
