"""Exact discretisation of linear time-invariant parts: the matrix exponential, imported on use.

The filters (state-variable filter, reference filter, command filter) are discretised once, when a
controller is built, with ``scipy.linalg.expm`` (Pade approximation with scaling and squaring; the
step itself never needs it). ``scipy.linalg`` takes a large share of an FMU's load time, so it is
imported here, on the first discretisation, not when the controller's modules are imported.
"""
from __future__ import annotations

import numpy as np

__all__ = ["expm"]


def expm(M: np.ndarray) -> np.ndarray:
    """``exp(M)`` of a square matrix (``scipy.linalg.expm``, imported on first use)."""
    from scipy.linalg import expm as _expm
    return _expm(M)
