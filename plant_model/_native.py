"""The plants' compiled RK4 steps (``_plant.c``), loaded once through :mod:`fmu_src.native`.

:func:`library` is the bound library, or ``None`` (``NFBC_KERNEL=0``, no compiler, not loadable):
the plant modules then run their Python reference steps, which give the same bits
(tests/plant/test_native_plant.py). An FMU ships ``_plant.so`` prebuilt next to ``_plant.c``
(cosim/build.py); elsewhere the library is compiled on first use into the per-user cache.
"""
from __future__ import annotations

import ctypes
import math
from pathlib import Path
from typing import Callable

import numpy as np

from fmu_src import native

__all__ = ["SOURCE", "PREBUILT", "library", "CompiledStep"]

SOURCE = Path(__file__).with_name("_plant.c")
PREBUILT = SOURCE.with_suffix(".so")
_loaded: list = []  # [library or None] once load() has been tried


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    P, D, I = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    for name in ("nfbc_flexible_joint_step", "nfbc_dc_motor_arm_step"):
        fn = getattr(lib, name)
        # coefficients and their count, state (in/out) and its length, u, h, substeps
        fn.argtypes = [P, I, P, I, D, D, I]
        fn.restype = I                  # 0, or 1: sizes or substeps refused, state untouched
    return lib


def library() -> ctypes.CDLL | None:
    """The compiled plant steps, or ``None``; looked up once per process.

    Returns
    -------
    ctypes.CDLL or None
        With ``nfbc_flexible_joint_step`` and ``nfbc_dc_motor_arm_step`` bound.
    """
    if not _loaded:
        lib = native.load(SOURCE, PREBUILT)
        try:
            _loaded.append(_bind(lib) if lib is not None else None)
        except AttributeError:  # a stale library without these functions
            _loaded.append(None)
    return _loaded[0]


_INT_MAX = 2**31 - 1
_F64 = np.dtype(np.float64)


class CompiledStep:
    """A plant's step through its compiled twin, with the checks of its Python reference.

    Parameters
    ----------
    function : str
        Name of the C step in ``_plant.c``: ``(coefficients, their count, state in/out, its
        length, u, h, substeps)``.
    n_state : int
        Length of the state.
    coefficients : callable
        ``coefficients(p) -> tuple of float``: what the reference computes from the parameters,
        in the order the C step reads them (cached for the last parameter object).
    reference : callable
        ``reference(x, u, h, p, substeps)``, the Python step that gives the same bits; it runs
        instead when there is no library, and for the arguments only it handles or refuses
        (a substeps count that is not an int in [1, 2^31 - 1], a state of another shape).
    """

    def __init__(self, function: str, n_state: int, coefficients: Callable, reference: Callable):
        self.function, self.n_state = function, n_state
        self.coefficients, self.reference = coefficients, reference
        self._state = ctypes.c_double * n_state
        self._last: tuple = (None, None, 0)   # (parameters, their ctypes coefficients, count)
        self._fn = None                     # the entry point, without argtypes (see __call__)
        self._shape = (n_state,)
        self._h: tuple = (None, None)         # (h, ctypes.c_double(h)) last used

    def _entry(self, lib: ctypes.CDLL):
        # A function object of its own, without argtypes: ctypes converts each argument in C
        # (no from_param call per argument); the arguments are passed as the C step declares
        # them: ctypes arrays for the pointers, Python ints (C int) and c_double objects.
        fn = lib[self.function]
        fn.restype = ctypes.c_int
        self._fn = fn
        return fn

    def __call__(self, x, u: float, h: float, p, substeps: int) -> np.ndarray:
        lib = library()
        if lib is None or type(substeps) is not int or not 1 <= substeps <= _INT_MAX:
            return self.reference(x, u, h, p, substeps)
        # the reference's checks, in its order, with plain floats for the state
        if not (h > 0.0 and math.isfinite(h)):
            raise ValueError(f"step size h={h!r}: must be finite and > 0")
        # (a float64 dtype that is not numpy's own descriptor object takes the conversion too)
        if type(x) is not np.ndarray or x.dtype is not _F64 or not x.flags.c_contiguous:
            x = np.ascontiguousarray(x, dtype=float)
        if x.shape != self._shape:       # what the reference refuses when it unpacks the state
            return self.reference(x, u, h, p, substeps)
        if not (all(map(math.isfinite, x.tolist())) and math.isfinite(u)):
            raise ValueError(f"plant state {x!r} or input u={u!r} is not finite")
        last = self._last
        if last[0] is not p:
            values = self.coefficients(p)
            last = self._last = (p, (ctypes.c_double * len(values))(*values), len(values))
        state = self._state.from_buffer_copy(x)
        fn = self._fn or self._entry(lib)
        step = self._h
        if step[0] != h:                 # one c_double per step size (never changed in place)
            step = self._h = (h, ctypes.c_double(h))
        if fn(last[1], last[2], state, self.n_state, ctypes.c_double(u), step[1], substeps):
            return self.reference(x, u, h, p, substeps)   # refused (never for these sizes)
        return np.frombuffer(state)      # the new state, in the buffer the step wrote
