"""Commissioning of the controller's step: the first sample, and the hand-over to tracking (rules
extrapolated, the smoothing level chosen from the noise measured while commissioning, the RLS
restarted at the tracking covariance).

A mixin of :class:`fmu_src.core.stack.Controller` (the excitation itself is
:mod:`fmu_src.core.excitation`).
"""
from __future__ import annotations

import math

import numpy as np

from .excitation import AdaptiveExcitation
from .state import PHASE_TRACKING, ControllerState

__all__ = ["Commissioning"]


class Commissioning:
    """The first sample and the start of tracking. (mixin of ``Controller``)"""

    def _start(self, s: ControllerState, y: float) -> None:
        cfg = self.config
        if cfg.x0 is None:
            s.xe[:] = 0.0
            s.xe[0] = y
        else:
            s.xe[:self.m] = cfg.x0
        if self.C is not None:
            s.wy[:] = self.svf_y.rest_state(y)
            s.wu[:] = 0.0

    def _start_tracking(self, s: ControllerState) -> None:
        cfg, m = self.config, self.m
        self._settled_estimate(s)
        if cfg.extended and not cfg.observer_model_while_commissioning and self.exact is None:
            # Bumpless hand-over: sigma_hat carried the whole model error while the observer ran on
            # the prior model; the part the identified model now explains is taken out of it.
            x, u = s.xe[:m], s.u
            F_prior, _ = self._model(self.theta_prior)
            F_id, _ = self._model(s.theta)
            s.xe[m] -= (F_id(x, u)[m - 1] - F_prior(x, u)[m - 1]) / self.sigma_gain
        if cfg.extrapolate_rules and cfg.identify and s.P[0].shape[0] == self.models[0].n_params:
            for mdl, t, P in zip(self.models, s.theta, s.P):
                mdl.extrapolate_rules(t, P, self.per_sample.P0)
        s.level = self._smoothing_level(s)
        s.phase = PHASE_TRACKING
        s.xi = s.xe[:m].copy()
        s.theta_ref = [t.copy() for t in s.theta]
        s.id_level, s.k_change = math.nan, -1
        for j, (mdl, act) in enumerate(zip(self.models, self.active)):
            n = mdl.n_params if act is None else len(act)
            s.P[j] = self.per_sample.track_P0 * np.eye(n)

    def _settled_estimate(self, s: ControllerState) -> None:
        """Tracking starts from the identifier's filtered derivatives of ``y``.

        The arm has settled (``settle_time`` at u = 0), but the high-gain observer's estimates of
        the derivatives of ``y`` are at any sample its response to the latest measurement
        increments: on an encoder, one count that falls on the hand-over sample gives x_hat_4 of
        about ``q / eta^3`` (for 4096 counts about 500 rad/s^3) and sigma_hat as much again,
        which the bumpless hand-over and the first control turn into a kick of the arm. The
        state-variable filter of the identifier (``svf_lambda``) holds the same derivatives
        averaged over the counts; with the arm at rest its lag costs nothing. sigma_hat is
        taken consistent with them on the model the observer ran on while commissioning (the
        bumpless hand-over then moves it onto the identified one). The exact-model anchor keeps
        the observer's state."""
        if self.C is None or self.exact is not None:
            return
        m = self.m
        w = s.wy                          # y_f, y_f', ..., y_f^(m) of the filter of order m + 1
        s.xe[1:m] = w[1:m]
        if self.config.extended:
            F, _ = self._model(s.theta if self.config.observer_model_while_commissioning
                               else self.theta_prior)
            s.xe[m] = (w[m] - F(s.xe[:m], s.u)[m - 1]) / self.sigma_gain

    def _smoothing_level(self, s: ControllerState) -> int:
        """The first level whose predicted noise-induced RMS du is within ``du_noise``
        (noise.py), from the noise measured while commissioning and the identified input gain."""
        if len(self.levels) == 1:
            return 0
        noise = AdaptiveExcitation.noise_std(s.comm)
        mdl = self.models[0]
        g = abs(mdl.g_value(s.xe[:self.m], s.theta[0]))
        g = max(g, self.config.g_min, 1e-300)
        for j, (_, _, S) in enumerate(self.levels):
            if math.isfinite(S) and noise * S / g <= self.config.du_noise:
                return j
        finite = [j for j, (_, _, S) in enumerate(self.levels) if math.isfinite(S)]
        return min(finite, key=lambda j: self.levels[j][2]) if finite else 0
