"""What measurement noise does to ``u``, and the smoothing chosen from it.

Measurement noise on ``y`` reaches ``u`` through the high-gain observer: the control law uses
``x_hat_m`` (here ``y'''``) with the weight ``c_1 + ... + c_m`` and the observer's estimates of the
higher derivatives carry the noise amplified by ``(1/eta)^j``. Two things reduce it, each at a
price in tracking: a lower observer bandwidth (larger ``eta``) and a first-order filter on the
output ``u`` (time constant ``tau_u``; the observer and the identifier see the filtered, applied
``u``). :data:`LEVELS` is the ladder of ``(eta factor, tau_u)`` pairs, from none to strong.

``beta_hat u = form_num . x_hat - sigma_hat - alpha_hat(x_hat)``. :func:`noise_gain` closes the
loop on the observer's own model of the plant (a chain of ``m`` integrators driven by
``beta_hat u``, ``alpha_hat`` left out), feeds a unit impulse into the measurement (the observer's
own RK4 sub-steps, ``y`` interpolated, ``u`` held and filtered) and returns the H2 norm ``S`` of
``beta_hat (u_k - u_(k-1))`` (infinite when that loop is not stable: the level is unusable):
white noise of std ``s`` on ``y`` then gives an RMS change of ``u``
of about ``s S / beta_hat`` per sample. The controller measures ``s`` while commissioning
(excitation.AdaptiveExcitation.noise_std) and, at the start of tracking, takes the first level
whose predicted RMS du is within the configuration's ``du_noise``.
"""
from __future__ import annotations

import functools
import math

import numpy as np
from scipy.linalg import expm

from .observer import Observer

__all__ = ["LEVELS", "noise_gain", "level_constants"]

# (factor on eta, output filter time constant tau_u [s]); level 0 is the design itself
# (measured: beyond (1.25, 0.02) the tracking error grows faster than du falls, and at 1e-3 rad
# of noise du no longer falls below about 3 N.m: the ladder stops there)
LEVELS = ((1.0, 0.0), (1.0, 0.005), (1.0, 0.01), (1.0, 0.015), (1.0, 0.02), (1.25, 0.02))


def filter_coefficient(tau_u: float, T: float) -> float:
    """``a`` of ``u_k = a u_(k-1) + (1 - a) u_raw,k`` (exact for a first-order lag; 0: none)."""
    return math.exp(-T / tau_u) if tau_u > 0 else 0.0


@functools.lru_cache(maxsize=256)
def noise_gain(m: int, eta: float, L: tuple, substeps: int, T: float, form_x: tuple,
               sigma_gain: float, a: float, n_samples: int = 0) -> float:
    """H2 norm of ``beta_hat du`` for a unit impulse of ``y`` (see the module docstring)."""
    obs = Observer(m, eta, L, True, substeps, np.eye(m))
    fx = np.asarray(form_x, float)
    n = n_samples or int(round(max(4.0, 400.0 * eta) / T))

    def F(x, w):
        out = np.empty(m)
        out[:m - 1] = x[1:m]
        out[m - 1] = w
        return out

    # one sample of the observer is linear in (x_hat, y_(k-1), y_k, w): its matrices from the
    # observer's own integration of unit inputs
    N = m + 1

    def one(xe, y_prev, y, w):
        xe = np.array(xe, float)
        obs.advance(xe, y_prev, y, w, T, F, None)
        return xe

    A = np.column_stack([one(np.eye(N)[j], 0.0, 0.0, 0.0) for j in range(N)])
    b_prev, b_now, b_w = one(np.zeros(N), 1.0, 0.0, 0.0), one(np.zeros(N), 0.0, 1.0, 0.0), \
        one(np.zeros(N), 0.0, 0.0, 1.0)
    c = np.concatenate([fx, [-sigma_gain]])
    # the plant as the observer's model: a chain of m integrators driven by w = beta u, held
    M = np.zeros((m + 1, m + 1))
    M[:m - 1, 1:m] = np.eye(m - 1)
    M[m - 1, m] = 1.0
    E = expm(M * T)
    Phi, Gam = E[:m, :m], E[:m, m]
    z = np.zeros(m)
    xe = np.zeros(N)
    w_prev = y_prev = 0.0
    total = 0.0
    for k in range(n):
        y = z[0] + (1.0 if k == 0 else 0.0)
        xe = A @ xe + b_prev * y_prev + b_now * y + b_w * w_prev
        w = a * w_prev + (1.0 - a) * float(c @ xe)
        total += (w - w_prev) ** 2
        z = Phi @ z + Gam * w
        w_prev, y_prev = w, y
        if not math.isfinite(total) or total > 1e300:
            return math.inf
    tail = abs(w_prev) + float(np.abs(xe).sum()) + float(np.abs(z).sum())
    return math.sqrt(total) if tail < 1e-6 * (1.0 + math.sqrt(total)) else math.inf


def level_constants(cfg, form_num: np.ndarray, sigma_gain: float) -> list[tuple[float, float, float]]:
    """``(eta, a, S)`` of every level of :data:`LEVELS` for a configuration (extended observer)."""
    m = cfg.structure.m
    out = []
    for factor, tau in LEVELS:
        eta = min(1.0, cfg.eta * factor)
        a = filter_coefficient(tau, cfg.T)
        S = noise_gain(m, eta, tuple(float(v) for v in cfg.L), cfg.observer_substeps, cfg.T,
                       tuple(float(v) for v in form_num[:m]), sigma_gain, a)
        out.append((eta, a, S))
    return out
