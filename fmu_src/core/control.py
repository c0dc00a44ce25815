"""Control stage of the controller's step: the reference ``y_d`` and its derivatives, and the
backstepping law (13)-(15) with its adaptive bounds, on a tracking sample; the commissioning
sample's excitation.

A mixin of :class:`fmu_src.core.stack.Controller` (the law itself is
:mod:`fmu_src.core.backstepping`).
"""
from __future__ import annotations

import math

from .errors import ControllerError
from .state import ControllerState

__all__ = ["Control"]


class Control:
    """The control ``u_k`` of one sample (mixin of ``Controller``)."""

    def _excitation_u(self, work: ControllerState, y: float, bridged: bool) -> float:
        """``u_k`` while commissioning: the adaptive probe and excitation, or the fixed one."""
        if self.adaptive is not None:
            return self.adaptive(work.comm, work.k, y, float(work.xe[1]), bridged)
        return self.excitation(work.k * self.config.T) if work.k < self.n_excite else 0.0

    def _control(self, work: ControllerState, y_ref: float | None, t_idx: int):
        """``u_k`` of a tracking sample: reference, backstepping, anti-windup of ``K_hat``; the
        diagnostics y_d, z, x_d written to ``work.diag``. Returns ``(u, out, K_before, y_d)``
        (``out`` the law's terms, ``K_before`` the bounds before this sample's update)."""
        cfg, m = self.config, self.m
        x = work.xe[:m]
        if cfg.ref_source == "external":
            r = float("nan") if y_ref is None else float(y_ref)
            if not math.isfinite(r):
                raise ControllerError(f"external reference y_ref={y_ref!r} is not finite")
            if t_idx == 0:
                work.wr[:] = 0.0
                work.wr[0] = r
        else:
            r = self.reference.square(t_idx)
        yd = self.reference.derivatives(work.wr, r)
        self.reference.advance(work.wr, r)
        sigma_comp = self.sigma_gain * work.xe[m] if cfg.extended else 0.0
        fg = None
        if self.kernel is not None:
            fg = self.kernel.last(work.theta[0], x)
        if self.exact is not None:
            drift, gm = self.exact(x)
            fg = (float(drift[m - 1]), float(gm))
        K_before = work.K.copy()
        out = self.backstepping.control(
            x, sigma_comp, yd, {mdl.i: t for mdl, t in zip(self.models, work.theta)},
            work.K, work.mem, work.cf, fg_last=fg)
        u = out["u"]
        if abs(u) > cfg.u_max:
            work.K[:] = K_before          # anti-windup: the adaptive bounds hold while saturated
        work.diag[0] = yd[0]
        work.diag[1:1 + m] = out["z"]
        work.diag[1 + m:1 + 2 * m] = out["x_d"]
        return u, out, K_before, yd[0]
