"""Recording of a run: ``result.csv`` written incrementally, ``summary.json`` at the end.

``result.csv`` follows FMPy's CSV layout: a header of quoted names, ``"time"`` first, then one
row per communication point, values written with ``repr`` (shortest string that reads back to
the same double). Rows are written and flushed in blocks of ``flush_every`` rows (and on
:meth:`CsvRecorder.flush` and :meth:`CsvRecorder.close`), so a run that fails or is interrupted keeps
what it computed, and the file holds whole rows only. Booleans are written as 0/1.

Memory: the recorder holds in memory only the columns named in ``keep`` (8 bytes per value); any
other column asked for with :meth:`CsvRecorder.column` is read back from the file (0.6 s per
column for a 1-h run of 361,000 rows). The master keeps none, so a run's memory does not grow
with its length (benchmarks/long_run.py).

Row ``k`` holds the sample at ``t_k = t0 + k h``: the values in effect over ``[t_k, t_(k+1))``
(see :mod:`cosim.engine.fmpy_engine` for which values each algorithm records).

Speed: the rows of a block are formatted together by ``_csv.c`` (Ryu's shortest digits, laid out as
``repr``: the same bytes, tests/cosim/test_csv_format.py), about 1 us per row of 28 columns instead
of 13 us for ``repr`` in Python, which remains the fallback (``NFBC_KERNEL=0``, no C compiler;
compiled on first use by :mod:`fmu_src.native`).
"""
from __future__ import annotations

import ctypes
import json
import math
from array import array
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

__all__ = ["CsvRecorder", "write_summary", "read_result", "format_rows"]

_CSV_SOURCE = Path(__file__).with_name("_csv.c")
_MAX_CHARS = 25  # of one value and its separator: "-1.2345678901234567e-308,"
_formatter: list = []  # [nfbc_format_rows or None] once looked up


def _compiled_formatter():
    """``nfbc_format_rows`` of ``_csv.c``, or None (``NFBC_KERNEL=0``, no compiler)."""
    if not _formatter:
        from fmu_src import native

        lib = native.load(_CSV_SOURCE)
        fn = None
        if lib is not None:
            try:
                fn = lib.nfbc_format_rows
                L = ctypes.c_long
                fn.argtypes = [ctypes.c_void_p, L, L, L, ctypes.c_char_p, L]
                fn.restype = ctypes.c_long
            except AttributeError:
                fn = None
        _formatter.append(fn)
    return _formatter[0]


def format_rows(values: array, width: int) -> str:
    """CSV lines of the row-major doubles ``values``, ``width`` per row, each value as ``repr``.

    Parameters
    ----------
    values : array.array of "d"
        ``n * width`` values.
    width : int
        Values per row, >= 1.

    Returns
    -------
    str
        ``n`` lines, each ended by a newline: ``",".join(map(repr, row)) + "\n"`` for every row.
    """
    if width < 1 or len(values) % width:
        raise ValueError(f"{len(values)} values do not make rows of width={width!r}")
    n = len(values) // width
    if n == 0:
        return ""
    fn = _compiled_formatter()
    if fn is None:
        return ((",".join(["%r"] * width) + "\n") * n) % tuple(values)
    if not isinstance(values, array) or values.typecode != "d":
        values = array("d", values)      # the C formatter reads doubles
    size = n * (_MAX_CHARS * width + 1)
    buf = ctypes.create_string_buffer(size)
    address, n_values = values.buffer_info()
    length = fn(address, n_values, n, width, buf, size)
    if length < 0:        # the formatter checks the sizes again; never for these
        raise ValueError(f"_csv.c refused {n} rows of {width} values ({n_values} given)")
    return ctypes.string_at(buf, length).decode("ascii")


class CsvRecorder:
    """Append rows to ``DIR/result.csv``; keep some columns in memory for the summary.

    Parameters
    ----------
    out_dir : Path
        Run directory (created if missing).
    columns : sequence of str
        Column names after ``time``.
    flush_every : int
        Rows between flushes to disk.
    keep : iterable of str, optional
        Columns (``"time"`` included) held in memory for :meth:`column`; names that are not
        columns are ignored. Default: every column.
    """

    def __init__(self, out_dir: Path, columns: Sequence[str], flush_every: int = 100,
                 keep: Iterable[str] | None = None):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.out_dir / "result.csv"
        self.columns = list(columns)
        self.flush_every = max(1, int(flush_every))
        names = ["time", *self.columns]
        wanted = set(names) if keep is None else set(keep)
        # column name -> (index in the row, values); first occurrence wins, as in column()
        self._kept: dict[str, tuple[int, array]] = {}
        for j, name in enumerate(names):
            if name in wanted and name not in self._kept:
                self._kept[name] = (j, array("d"))
        self._kept_items = tuple(self._kept.values())
        self._n_values = len(self.columns)
        self._n_rows = 0
        self._last_time: float | None = None
        self._width = 1 + len(self.columns)
        self._pending = array("d")  # rows not yet written (at most flush_every), row-major
        self._file = open(self.path, "w", encoding="utf-8", newline="\n")
        self._file.write(",".join(f'"{c}"' for c in names) + "\n")
        self._file.flush()

    def __enter__(self) -> "CsvRecorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def n_rows(self) -> int:
        return self._n_rows

    @property
    def last_time(self) -> float | None:
        return self._last_time

    def write_row(self, t: float, values: Sequence[float]) -> None:
        """Append the sample at time ``t``; ``values`` in column order.

        The row is written with the next :meth:`flush` (every ``flush_every`` rows). Raises
        ValueError, writing nothing, when the number of values is not the number of columns or a
        value is not a number.
        """
        if len(values) != self._n_values:
            raise ValueError(f"row at t = {t} has {len(values)} values for "
                             f"{len(self.columns)} columns")
        pending = self._pending
        start = len(pending)
        try:  # numbers go straight into the array (converted as float() would)
            pending.append(float(t))
            pending.extend(values)
        except TypeError:  # something float() may still read (e.g. a numeric string), or not
            del pending[start:]
            pending.extend([float(t), *map(float, values)])
        for j, kept in self._kept_items:
            kept.append(pending[start + j])
        self._n_rows += 1
        self._last_time = pending[start]
        if len(pending) >= self._width * self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Write the rows recorded so far and flush the file."""
        pending, self._pending = self._pending, array("d")
        if self._file.closed:
            return
        if pending:
            self._file.write(format_rows(pending, self._width))
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()

    def column(self, name: str) -> np.ndarray | None:
        """All recorded values of one column (``"time"`` included); ``None`` if not recorded.

        Columns not kept in memory are read back from ``result.csv`` (its first ``n_rows`` rows).
        """
        if name in self._kept:
            return np.array(self._kept[name][1], dtype=float)
        if name != "time" and name not in self.columns:
            return None
        self.flush()
        j = 0 if name == "time" else 1 + self.columns.index(name)
        out = array("d")
        with open(self.path, encoding="utf-8") as f:
            f.readline()
            for i, line in enumerate(f):
                if i >= self._n_rows:
                    break
                out.append(float(line.split(",", j + 1)[j]))  # no split beyond column j
        return np.array(out, dtype=float)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_summary(out_dir: Path, summary: dict[str, Any]) -> Path:
    """Write ``DIR/summary.json`` (non-finite floats become ``null``)."""
    path = Path(out_dir) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n",
                   encoding="utf-8")
    tmp.replace(path)
    return path


def read_result(path: Path) -> np.ndarray:
    """Read a ``result.csv`` into a structured array with one field per column."""
    path = Path(path)
    if path.is_dir():
        path = path / "result.csv"
    with open(path, encoding="utf-8") as f:
        header = f.readline().rstrip("\n")
    names = [h.strip().strip('"') for h in header.split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.size == 0:
        data = np.zeros((0, len(names)))
    return np.rec.fromarrays([data[:, j] for j in range(len(names))],
                             dtype=[(n, float) for n in names])
