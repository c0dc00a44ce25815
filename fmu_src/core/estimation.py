"""Observer and identification stages of the controller's step: the identified (or exact) model,
the observer (12) on the kernel or numpy, the identified system (4) run in parallel, and the RLS
updates on filter or observer data.

A mixin of :class:`fmu_src.core.stack.Controller`.
"""
from __future__ import annotations

import numpy as np

from .errors import ControllerError
from .kernel import FastStep, KernelModel
from .rls import rls_update
from .rk4 import rk4_step
from .state import PHASE_COMMISSIONING, PHASE_TRACKING, ControllerState
from .structure import Known

__all__ = ["Estimation"]


class Estimation:
    """The model, the observer, the identified system and the RLS updates. (mixin of ``Controller``)"""

    def _model(self, theta: list):
        """``F_hat(x, u)`` and ``grad F_hat_1(x)`` of the identified (or exact) model."""
        s, m = self.config.structure, self.m
        if self.exact is not None:
            exact = self.exact

            def F_exact(x, u):
                drift, gm = exact(x)
                out = np.array(drift, dtype=float)
                out[m - 1] += gm * u
                return out
            return F_exact, None
        th = {mdl.i: t for mdl, t in zip(self.models, theta)}
        mdl_of = self.model_by_eq
        fv = [f.value if isinstance(f, Known) else None for f in s.f]
        gv = [g.value if isinstance(g, Known) else None for g in s.g]

        def F(x, u):
            out = np.empty(m)
            for i in range(m):
                w = x[i + 1] if i < m - 1 else u
                mdl = mdl_of.get(i + 1)
                if mdl is None:
                    out[i] = fv[i] + gv[i] * w
                else:
                    t = th[i + 1]
                    out[i] = mdl.f_value(x, t) + mdl.g_value(x, t) * w
            return out

        def grad_F1(x):
            mdl = mdl_of.get(1)
            e = np.zeros(m)
            if mdl is None:
                e[1] = gv[0]
                return e
            t = th[1]
            _, gf = mdl.f_grad(x, t)
            gval, gg = mdl.g_grad(x, t)
            out = gf + x[1] * gg
            out[1] += gval
            return out
        return F, grad_F1

    def _advance_observer(self, work: ControllerState, y: float, u_prev: float, F, grad_F1,
                          open_loop: bool = False) -> None:
        cfg, T = self.config, self.config.T
        if self.kernel is not None:
            km = self.kernel if work.level == 0 else self._kernel_at(work.level)
            theta = work.theta[0] if self._observer_uses_model(work) else self.theta_prior[0]
            rc = km.observer_advance(theta, work.xe, work.y_prev, y, u_prev, T,
                                     self.per_sample.observer_substeps, open_loop)
            if rc:
                raise ControllerError(f"observer state became non-finite: {work.xe!r}"
                                      if rc == 2 else "ANFIS firing strengths vanish "
                                      f"(x_hat={work.xe!r} far outside the premise range)")
        else:
            self.observers[work.level].advance(work.xe, work.y_prev, y, u_prev, T, F, grad_F1,
                                               open_loop)

    def _kernel_at(self, level: int):
        km = self.kernels[level]
        if km is None:
            obs = self.observers[level]
            km = self.kernels[level] = KernelModel(self.kernel.lib, self.config.structure,
                                                   self.models[0], obs.gain, obs.jac_inv,
                                                   exact=self.kernel.exact)
        return km

    def _fast_at(self, level: int):
        if self.fast is None:
            return None
        fast = self.fasts[level]
        if fast is None:
            fast = self.fasts[level] = FastStep(self, self._kernel_at(level))
        return fast

    def _advance_identified_system(self, s: ControllerState, u: float, F) -> None:
        """RK4 of the identified system (4), ``xi' = F_hat(xi, u)``, over one sample."""
        xi = s.xi
        if not np.all(np.isfinite(xi)):
            return                       # the identified model drifted away: shown as a gap
        if self.kernel is not None:
            xi = xi.copy()
            rc = self.kernel.model_advance(s.theta[0], xi, u, self.config.T,
                                           self.per_sample.observer_substeps)
            s.xi = xi if rc == 0 and np.all(np.abs(xi) < 1e6) else np.full(self.m, np.nan)
            return
        nsub = self.per_sample.observer_substeps
        dt = self.config.T / nsub
        try:
            for _ in range(nsub):
                xi = rk4_step(lambda _c, x: F(x, u), xi, dt)
        except ControllerError:
            xi = np.full(self.m, np.nan)
        s.xi = xi if np.all(np.abs(xi) < 1e6) else np.full(self.m, np.nan)

    def _observer_uses_model(self, s: ControllerState) -> bool:
        return s.phase == PHASE_TRACKING or self.config.observer_model_while_commissioning

    def _identifying(self, s: ControllerState) -> bool:
        if not self.config.identify:
            return False
        if s.phase == PHASE_COMMISSIONING:
            return s.k <= self.n_excite          # frozen while the plant settles
        return self.config.track_adapt != "none"

    def _rls_args(self, s: ControllerState, j: int):
        cfg = self.config
        if s.phase == PHASE_COMMISSIONING:
            ps = self.per_sample
            return ps.lam, ps.p_min, ps.p_max, None, "exponential"
        ps = self.per_sample
        return ps.track_lam, ps.track_p_min, ps.track_p_max, self.active[j], cfg.track_forgetting

    def _rls_filter(self, s: ControllerState, y: float) -> None:
        m = self.m
        dy = self.svf_y.derivatives(s.wy, y)                 # y_f .. y_f^(m+1)
        v = np.concatenate([dy[:m + 1], [1.0]])
        xs = self.C @ v                                      # x_1..x_m, x_m'
        uf = s.wu[0]
        mdl = self.models[0]
        phi, target = mdl.regression(xs[:m], uf, xs[m])
        if s.phase == PHASE_TRACKING and self.detector is not None:
            if self._change_and_restart(s, phi, target):
                return
        lam, pmin, pmax, act, forgetting = self._rls_args(s, 0)
        rls_update(s.theta[0], s.P[0], phi, target, lam, pmin, pmax,
                   mdl.lower if mdl.has_bounds else None, mdl.upper if mdl.has_bounds else None, act,
                   self.config.rls_normalize, forgetting)

    def _rls_observer(self, s: ControllerState, y: float, u: float, F, grad_F1) -> None:
        m = self.m
        xdot = self.observer.rhs(s.xe, y, u, F, grad_F1)
        x = s.xe[:m]
        for j, mdl in enumerate(self.models):
            i = mdl.i
            w = x[i] if i < m else u
            phi, target = mdl.regression(x, w, xdot[i - 1])
            lam, pmin, pmax, act, forgetting = self._rls_args(s, j)
            rls_update(s.theta[j], s.P[j], phi, target, lam, pmin, pmax,
                       mdl.lower if mdl.has_bounds else None, mdl.upper if mdl.has_bounds else None, act,
                       self.config.rls_normalize, forgetting)
        if not all(np.all(np.isfinite(t)) for t in s.theta):
            raise ControllerError("identifier consequents became non-finite")

    def _identified_diag(self, s: ControllerState) -> None:
        m, x = self.m, s.xe[:self.m]
        off_f, off_g = 1 + 2 * m, 1 + 3 * m
        for i in range(1, m + 1):
            mdl = self.model_by_eq.get(i)
            if mdl is None:
                s.diag[off_f + i - 1] = self.config.structure.f[i - 1].value
                s.diag[off_g + i - 1] = self.config.structure.g[i - 1].value
            elif self.kernel is not None:
                s.diag[off_f + i - 1], s.diag[off_g + i - 1] = self.kernel.last(s.theta[0], x)
            else:
                j = self.models.index(mdl)
                s.diag[off_f + i - 1] = mdl.f_value(x, s.theta[j])
                s.diag[off_g + i - 1] = mdl.g_value(x, s.theta[j])
