"""Restarts of the identifier after an abrupt plant change (filter data, equation m): the change
test on the normalised prediction error and the restart's RLS on the consequents together with the
filter's free-response terms (:mod:`fmu_src.core.identifier`).

A mixin of :class:`fmu_src.core.stack.Controller`.
"""
from __future__ import annotations

import math

import numpy as np

from .identifier import ChangeDetector, filter_transient_basis
from .rls import rls_update
from .state import ControllerState

__all__ = ["ChangeRestarts", "RESTART_G_FACTOR"]

# The restart's initial covariance of a g consequent (beta's, the input gain's) is change_P0 times
# max(1, RESTART_G_FACTOR (v / v_prior)^2), v its value at the start of tracking (the restart's
# fallback) and v_prior the configuration's prior; the f consequents start from change_P0. A
# payload step moves beta by a factor (about 2.2 on the Table 1 arm at m_p x 4) and the loop's
# recovery waits on it; relative to beta's own size, the restart releases it as much on an arm whose
# beta is low as on one whose beta is high (docs/design.md, row 6b).
RESTART_G_FACTOR = 1.5


class ChangeRestarts:
    """Change detection and the restart of the estimator. (mixin of ``Controller``)"""

    def _change_detection_setup(self) -> None:
        """Constants of the change test and of the restart (filter data, equation m only)."""
        cfg, m = self.config, self.m
        self.detector = None
        if not (cfg.change_threshold > 0 and self.C is not None and cfg.track_adapt != "none"):
            return
        self.detector = ChangeDetector(cfg.change_threshold, cfg.change_floor, cfg.change_window,
                                       cfg.T)
        self.n_holdoff = int(round(cfg.change_holdoff / cfg.T))
        self.n_restart = int(round(cfg.change_restart_time / cfg.T))
        mdl, act = self.models[0], self.active[0]
        n, n_svf = mdl.n_params, m + 1
        act = np.arange(n) if act is None else act
        # restart vector [theta; nu]: the adapting consequents and every filter-transient term
        self.restart_active = np.concatenate([act, n + np.arange(n_svf)])
        self.restart_lower = np.concatenate([mdl.lower, np.full(n_svf, -np.inf)])
        self.restart_upper = np.concatenate([mdl.upper, np.full(n_svf, np.inf)])
        # the g consequents among the restart's, with their priors (RESTART_G_FACTOR)
        cons = self.restart_active[:-n_svf]
        prior = self.theta_prior[0][cons]
        self.restart_g = np.flatnonzero((cons >= mdl.nf) & (prior != 0.0))
        self.restart_g_prior = prior[self.restart_g]

    def _change_and_restart(self, s: ControllerState, phi: np.ndarray, target: float) -> bool:
        """Test for an abrupt plant change; while a restart runs, do its RLS step.

        On a detected change (not within ``change_holdoff`` of the last one) the consequents go
        back to their values at the start of tracking (``change_fallback``), and for
        ``change_restart_time`` the adapting consequents are re-estimated from ``change_P0 I``
        (the g consequents' entries scaled by their size, ``RESTART_G_FACTOR``) together with
        free coefficients ``nu`` of the filter's free-response modes, which carry the old plant's
        part of the filtered data (identifier.py). sigma_hat is left alone: it estimates the error
        of the model against the plant before the change.

        Returns
        -------
        bool
            True when this sample's update was the restart's (no ordinary update then).
        """
        cfg, n_svf = self.config, self.m + 1
        theta = s.theta[0]
        ms = math.sqrt(1.0 + float(phi @ phi))
        change, s.id_level = self.detector.test(float(target - phi @ theta) / ms, s.id_level)
        since = s.k - s.k_change
        if change and (s.k_change < 0 or since > self.n_holdoff):
            s.k_change, since = s.k, 0
            if cfg.change_fallback:
                for t, ref in zip(s.theta, s.theta_ref):
                    t[:] = ref
            scale = np.ones(len(self.restart_active))
            v = theta[self.restart_active[self.restart_g]] / self.restart_g_prior
            scale[self.restart_g] = np.maximum(1.0, RESTART_G_FACTOR * v * v)
            s.P[0] = np.diag(self.per_sample.change_P0 * scale)
            s.nu[:] = 0.0
            s.nu_scale = ms
        if s.k_change < 0:
            return False
        if since >= self.n_restart:                  # restart over: drop the transient terms
            if s.P[0].shape[0] == len(self.restart_active):
                a = len(self.restart_active) - n_svf
                s.P[0] = s.P[0][:a, :a].copy()
                s.nu[:] = 0.0
            return False
        basis = s.nu_scale * filter_transient_basis(cfg.svf_lambda, n_svf, (since + 1) * cfg.T)
        aug = np.concatenate([theta, s.nu])
        rls_update(aug, s.P[0], np.concatenate([phi, basis]), target, self.per_sample.track_lam,
                   0.0, np.inf,
                   self.restart_lower, self.restart_upper, self.restart_active, cfg.rls_normalize,
                   cfg.track_forgetting)
        theta[:] = aug[:len(theta)]
        s.nu[:] = aug[len(theta):]
        return True
