"""scipy.linalg's matrix exponential and discrete Lyapunov solver, served from a table where one is
shipped.

The filters (state-variable filter, reference filter, command filter) are discretised with
``scipy.linalg.expm`` (Pade approximation with scaling and squaring) and the noise gains of the
smoothing levels (noise.py) solve a discrete Lyapunov equation with
``scipy.linalg.solve_discrete_lyapunov``, once per controller built: the step itself never needs
either. Importing ``scipy.linalg`` takes a large share of an FMU's load time (about 160 ms).

An FMU built by the project carries a table of those results (:data:`TABLE`, ``.npz`` beside this
module), computed at build with scipy for the configurations the FMU ships
(:func:`recording`, :func:`write_table`). It is keyed by the exact input: the dtype, shape and bytes
of every argument. An input found there gets the result scipy returned for that very input at build,
bit for bit, without importing scipy; any other input (another configuration, a parameter set by
the host, another step size) is computed by scipy, imported on first use, as without a table. The
source tree has no table: there every result is scipy's, computed when asked.
"""
from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Iterator

import numpy as np

__all__ = ["TABLE", "expm", "solve_discrete_lyapunov", "recording", "write_table", "read_table"]

TABLE = Path(__file__).with_name("_linalg_table.npz")

Key = tuple      # (function name, ((dtype str, shape, C-contiguous, bytes), ...))
_FUNCTIONS = ("expm", "solve_discrete_lyapunov")

_table: dict[Key, np.ndarray] | None = None     # TABLE's entries, read on first use
_recordings: list[dict[Key, tuple]] = []         # open recording() blocks, innermost last


def _key(name: str, args: tuple[np.ndarray, ...]) -> Key:
    # the layout too: scipy is called with the arrays as they are, and BLAS may round a product
    # of C-ordered arrays differently from that of the same values Fortran-ordered
    return name, tuple((a.dtype.str, a.shape, bool(a.flags.c_contiguous), a.tobytes())
                       for a in args)


def read_table(path: str | Path | None = None) -> dict[Key, tuple[tuple[np.ndarray, ...],
                                                                  np.ndarray]]:
    """``{key: (inputs, result)}`` of a table file written by :func:`write_table` (default
    :data:`TABLE`; ``{}`` when there is none)."""
    path = Path(TABLE if path is None else path)
    if not path.is_file():
        return {}
    out = {}
    with np.load(path, allow_pickle=False) as npz:
        names = sorted({n.rpartition(".")[0] for n in npz.files})
        for entry in names:                       # entry: "<function>.<index>"
            name = entry.rpartition(".")[0]
            args = []
            while f"{entry}.in{len(args)}" in npz.files:
                args.append(npz[f"{entry}.in{len(args)}"])
            args = tuple(args)
            out[_key(name, args)] = (args, npz[f"{entry}.out"])
    return out


def _shipped() -> dict[Key, np.ndarray]:
    global _table
    if _table is None:
        _table = {k: result for k, (_, result) in read_table().items()}
    return _table


def _call(name: str, *args) -> np.ndarray:
    args = tuple(np.asarray(a) for a in args)
    key = _key(name, args)
    result = _shipped().get(key)
    if result is None:
        import scipy.linalg                     # on first use only: not at import
        result = np.asarray(getattr(scipy.linalg, name)(*args))
        for rec in _recordings:
            rec[key] = (tuple(a.copy() for a in args), result.copy())
    return result.copy()                        # callers may write into what they get


def expm(M: np.ndarray) -> np.ndarray:
    """``exp(M)`` of a square matrix: ``scipy.linalg.expm``'s result (module docstring)."""
    return _call("expm", M)


def solve_discrete_lyapunov(A: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """``X`` with ``A X A^H - X + Q = 0``: ``scipy.linalg.solve_discrete_lyapunov``'s result
    (module docstring)."""
    return _call("solve_discrete_lyapunov", A, Q)


@contextlib.contextmanager
def recording() -> Iterator[dict]:
    """Collect ``{key: (inputs, result)}`` of every result computed with scipy inside the block
    (not those served from a shipped table: a build records with none; see cosim/build.py)."""
    rec: dict[Key, tuple] = {}
    _recordings.append(rec)
    try:
        yield rec
    finally:
        _recordings.remove(rec)


def write_table(entries: dict, path: str | Path) -> None:
    """Write ``{key: (inputs, result)}`` (from :func:`recording`) as a table file."""
    arrays = {}
    for i, ((name, _), (args, result)) in enumerate(sorted(entries.items(), key=_order)):
        if name not in _FUNCTIONS:
            raise ValueError(f"table entry of {name!r}: not one of {_FUNCTIONS}")
        for j, a in enumerate(args):
            arrays[f"{name}.{i}.in{j}"] = a
        arrays[f"{name}.{i}.out"] = result
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _order(item) -> tuple:
    """A stable order of table entries (the file's bytes depend on the inputs only)."""
    (name, parts), _ = item
    return name, parts
