"""Recursive least squares with exponential forgetting (Section 2 of the paper) and safeguards.

Model ``Y = phi . Theta`` (Section 2). One update with forgetting factor ``lam`` (0 < lam <= 1)::

    e     = Y - phi . theta
    K     = P phi / (lam + phi' P phi)
    theta = theta + K e
    P     = (P - K phi' P) / lam

Directional forgetting (``forgetting="directional"``, Bittanti, Bolzern and Campi 1990, after
Kulhavy 1987) forgets only along the direction of the current regressor, so that information about
directions the data do not excite (e.g. the collinear directions of closed-loop data) is kept
instead of winding up::

    r     = phi' P phi
    K     = P phi / (1 + r)
    theta = theta + K e
    eps   = lam - (1 - lam) / r                       (r > 0; no covariance update otherwise)
    P     = P - P phi phi' P / (1/eps + r)  =  P - eps / (lam (1 + r)) P phi phi' P

Along a regressor repeated for ever ``phi' P phi`` tends to ``(1 - lam) / lam`` (adaptation as
with exponential forgetting ``lam``); ``P`` is unchanged in directions orthogonal to ``P phi``.

Safeguards the paper leaves to its reference [14] (and which its Section 5 needs, see docs/design.md):
the eigenvalues of ``P`` are kept in ``[p_min, p_max]`` (no wind-up while the excitation is poor,
no loss of adaptation), ``P`` is re-symmetrised, and ``theta`` is projected onto box bounds
(e.g. the known bounds of a ``g_i``). Only an ``active`` subset of the parameters may be updated
(the others are frozen but still enter the prediction).

References
----------
L. Ljung, T. Soderstrom, "Theory and Practice of Recursive Identification", MIT Press, 1983.
R. Kulhavy, "Restricted exponential forgetting in real-time identification", Automatica 23(5),
589-600, 1987.
S. Bittanti, P. Bolzern, M. Campi, "Exponential convergence of a modified directional forgetting
identification algorithm", Systems & Control Letters 14(2), 131-137, 1990.
"""
from __future__ import annotations

import numpy as np

__all__ = ["rls_update", "clip_eigenvalues", "FORGETTING"]

FORGETTING = ("exponential", "directional")
_R_MIN = 1e-12          # below this phi' P phi the regressor carries no information (no P update)


def _inside(S: np.ndarray, p_min: float, p_max: float) -> bool:
    """Cheap sufficient test that every eigenvalue of the symmetric ``S`` lies in (p_min, p_max):
    ``S - p_min I`` and ``p_max I - S`` both have a Cholesky factor."""
    eye = np.eye(len(S))
    try:
        np.linalg.cholesky(S - p_min * eye)
        if np.isfinite(p_max):
            np.linalg.cholesky(p_max * eye - S)
    except np.linalg.LinAlgError:
        return False
    return True


def clip_eigenvalues(P: np.ndarray, p_min: float, p_max: float) -> np.ndarray:
    """Symmetric ``P`` with its eigenvalues clipped to ``[p_min, p_max]`` (returns a new array)."""
    S = 0.5 * (P + P.T)
    if _inside(S, p_min, p_max):         # the common case, without an eigendecomposition
        return S
    w, V = np.linalg.eigh(S)
    if w[0] >= p_min and w[-1] <= p_max:
        return S
    # S moved along the eigenvectors whose eigenvalues leave the bounds only: the directions
    # within the bounds keep their information exactly (a full V diag(w) V' reconstruction would
    # add rounding of the largest eigenvalue, up to p_max / p_min times the smallest, to all)
    shift = np.clip(w, p_min, p_max) - w
    out = shift != 0.0
    Vo = V[:, out]
    Q = S + (Vo * shift[out]) @ Vo.T
    return 0.5 * (Q + Q.T)


def rls_update(theta: np.ndarray, P: np.ndarray, phi: np.ndarray, y: float, lam: float,
               p_min: float = 0.0, p_max: float = np.inf,
               lower: np.ndarray | None = None, upper: np.ndarray | None = None,
               active: np.ndarray | None = None, normalize: bool = False,
               forgetting: str = "exponential") -> float:
    """One RLS step, in place on ``theta`` (shape (n,)) and ``P`` (shape (n, n) or (a, a)).

    Parameters
    ----------
    theta : ndarray, shape (n,)
        Parameter estimate, updated in place.
    P : ndarray
        Covariance of the active parameters, shape ``(a, a)`` with ``a = len(active)`` (``n`` when
        ``active`` is None); updated in place.
    phi : ndarray, shape (n,)
        Regressor.
    y : float
        Measured target.
    lam : float
        Forgetting factor in (0, 1].
    p_min, p_max : float
        Bounds on the eigenvalues of ``P`` (0 and inf switch them off).
    lower, upper : ndarray, shape (n,), optional
        Box bounds for projection (``-inf``/``inf`` entries are free).
    active : ndarray of int, optional
        Indices of the parameters that adapt.
    normalize : bool
        Divide regressor and target by ``sqrt(1 + phi . phi)`` (normalised RLS): each sample then
        carries bounded information, which keeps the covariance bounds meaningful when the
        regressors are large.
    forgetting : {"exponential", "directional"}
        How old information is discounted (module docstring).

    Returns
    -------
    float
        The a-priori prediction error ``y - phi . theta``.
    """
    if forgetting not in FORGETTING:
        raise ValueError(f"forgetting={forgetting!r}: must be one of {FORGETTING}")
    e = float(y - phi @ theta)
    e_prior = e
    if normalize:
        ms = float(np.sqrt(1.0 + phi @ phi))
        phi = phi / ms
        e = e / ms
    pa = phi if active is None else phi[active]
    Pphi = P @ pa
    r = float(pa @ Pphi)
    K = Pphi / ((1.0 if forgetting == "directional" else lam) + r)
    if active is None:
        theta += K * e
    else:
        theta[active] += K * e
    if forgetting == "directional":
        if r > _R_MIN:
            eps = lam - (1.0 - lam) / r
            P -= (eps / (lam * (1.0 + r))) * np.outer(Pphi, Pphi)
    else:
        P -= np.outer(K, Pphi)
        P /= lam
    if p_min > 0.0 or np.isfinite(p_max):
        P[...] = clip_eigenvalues(P, p_min, p_max)
    else:
        P[...] = 0.5 * (P + P.T)
    if lower is not None:
        np.maximum(theta, lower, out=theta)
    if upper is not None:
        np.minimum(theta, upper, out=theta)
    return e_prior
