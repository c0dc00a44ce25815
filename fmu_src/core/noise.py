"""What measurement noise does to ``u``, and the smoothing chosen from it.

Measurement noise on ``y`` reaches ``u`` through the high-gain observer: the control law uses
``x_hat_m`` (here ``y'''``) with the weight ``c_1 + ... + c_m`` and the observer's estimates of the
higher derivatives carry the noise amplified by ``(1/eta)^j``. Two things reduce it, each at a
price in tracking: a lower observer bandwidth (larger ``eta``) and a first-order filter on the
output ``u`` (time constant ``tau_u``; the observer and the identifier see the filtered, applied
``u``). :data:`LEVELS` is the ladder of ``(eta factor, tau_u)`` pairs, from none to strong.

``beta_hat u = form_num . x_hat - sigma_hat - alpha_hat(x_hat)``. :func:`noise_gain` closes the
loop on the observer's own model of the plant (a chain of ``m`` integrators driven by
``beta_hat u``, ``alpha_hat`` left out), and returns, for white noise of unit std on the
measurement (the observer's own RK4 sub-steps, ``y`` interpolated, ``u`` held and filtered), the
H2 norm ``S`` (a discrete Lyapunov equation, solved by scipy: discretize.py) of
``beta_hat (u_k - u_(k-1))`` (infinite when that loop is not stable: the level is unusable):
white noise of std ``s`` on ``y`` then gives an RMS change of ``u`` of about ``s S / beta_hat``
per sample. The controller measures ``s`` while commissioning
(excitation.AdaptiveExcitation.noise_std) and, at the start of tracking, takes the first level
whose predicted RMS du is within the configuration's ``du_noise``.
"""
from __future__ import annotations

import functools
import math

import numpy as np

from .discretize import solve_discrete_lyapunov
from .errors import ConfigError, ControllerError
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
               sigma_gain: float, a: float) -> float:
    """H2 norm of ``beta_hat du`` for white noise of unit std on ``y`` (module docstring);
    ``inf`` when the loop is not stable."""
    obs = Observer(m, eta, L, True, substeps, np.eye(m))
    fx = np.asarray(form_x, float)
    N = m + 1

    def F(x, w):
        out = np.empty(m)
        out[:m - 1] = x[1:m]
        out[m - 1] = w
        return out

    # one sample of the observer is linear in (x_hat, y_(k-1), y_k, w): its matrices from the
    # observer's own integration of unit inputs
    def one(xe, y_prev, y, w):
        xe = np.array(xe, float)
        obs.advance(xe, y_prev, y, w, T, F, None)
        return xe

    A = np.column_stack([one(np.eye(N)[j], 0.0, 0.0, 0.0) for j in range(N)])
    b_prev, b_now, b_w = (one(np.zeros(N), 1.0, 0.0, 0.0), one(np.zeros(N), 0.0, 1.0, 0.0),
                          one(np.zeros(N), 0.0, 0.0, 1.0))
    c = np.concatenate([fx, [-sigma_gain]])
    # the plant as the observer's model: a chain of m integrators driven by w = beta u, held
    Phi = np.array([[T ** (j - i) / math.factorial(j - i) if j >= i else 0.0
                     for j in range(m)] for i in range(m)])
    Gam = np.array([T ** (m - i) / math.factorial(m - i) for i in range(m)])
    # state s_k = (x_hat_k, w_k, y_k, z_(k+1)); noise n_(k+1) enters y_(k+1) = z_(k+1),1 + n
    n_s = N + 2 + m

    def step(sv, noise):
        xe, w, y, z = sv[:N], sv[N], sv[N + 1], sv[N + 2:]
        y1 = z[0] + noise
        xe1 = A @ xe + b_prev * y + b_now * y1 + b_w * w
        w1 = a * w + (1.0 - a) * float(c @ xe1)
        z1 = Phi @ z + Gam * w1
        return np.concatenate([xe1, [w1, y1], z1]), w1 - w

    cols = [step(np.eye(n_s)[j], 0.0) for j in range(n_s)]
    Fm = np.column_stack([s_ for s_, _ in cols])
    H = np.array([d for _, d in cols])
    G, D = step(np.zeros(n_s), 1.0)
    if not np.all(np.isfinite(Fm)) or np.max(np.abs(np.linalg.eigvals(Fm))) >= 1.0 - 1e-9:
        return math.inf
    P = solve_discrete_lyapunov(Fm, np.outer(G, G))
    h2 = float(H @ P @ H) + D * D
    return math.sqrt(h2) if math.isfinite(h2) and h2 >= 0 else math.inf


def level_constants(cfg, form_num: np.ndarray, sigma_gain: float,
                    substeps: int) -> list[tuple[float, float, float]]:
    """``(eta, a, S)`` of every level of :data:`LEVELS` for a configuration (extended observer),
    whose observer takes ``substeps`` RK4 sub-steps per sample."""
    m = cfg.structure.m
    out = []
    for factor, tau in LEVELS:
        eta = min(1.0, cfg.eta * factor)
        a = filter_coefficient(tau, cfg.T)
        try:
            S = noise_gain(m, eta, tuple(float(v) for v in cfg.L), substeps, cfg.T,
                           tuple(float(v) for v in form_num[:m]), sigma_gain, a)
        except (ConfigError, ControllerError, ArithmeticError, ValueError,
                np.linalg.LinAlgError):
            S = math.inf            # a level this configuration cannot use
        out.append((eta, a, S))
    return out
