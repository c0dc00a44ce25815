"""The plants' compiled RK4 steps (``_plant.c``), loaded once through :mod:`fmu_src.native`.

:func:`library` is the bound library, or ``None`` (``NFBC_KERNEL=0``, no compiler, not loadable):
the plant modules then run their Python reference steps, which give the same bits
(tests/plant/test_native_plant.py). An FMU ships ``_plant.so`` prebuilt next to ``_plant.c``
(cosim/build.py); elsewhere the library is compiled on first use into the per-user cache.
"""
from __future__ import annotations

import ctypes
from pathlib import Path

from fmu_src import native

__all__ = ["SOURCE", "PREBUILT", "library"]

SOURCE = Path(__file__).with_name("_plant.c")
PREBUILT = SOURCE.with_suffix(".so")
_loaded: list = []  # [library or None] once load() has been tried


def _bind(lib: ctypes.CDLL) -> ctypes.CDLL:
    P, D, I = ctypes.c_void_p, ctypes.c_double, ctypes.c_int
    for name in ("nfbc_flexible_joint_step", "nfbc_dc_motor_arm_step"):
        fn = getattr(lib, name)
        fn.argtypes = [P, P, D, D, I]   # coefficients, state (in/out), u, h, substeps
        fn.restype = None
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
