"""Recording of a run: ``result.csv`` written incrementally, ``summary.json`` at the end.

``result.csv`` follows FMPy's CSV layout: a header of quoted names, ``"time"`` first, then one
row per communication point, each value the shortest decimal that reads back to the same double
(``float(text)`` gives the value bit for bit). Rows are written and flushed in blocks of
``flush_every`` rows (and on :meth:`CsvRecorder.flush` and :meth:`CsvRecorder.close`), so a run
that fails or is interrupted keeps what it computed, and the file holds whole rows only. Booleans
are written as 0.0/1.0.

Memory: the recorder holds in memory only the columns named in ``keep`` (8 bytes per value); any
other column asked for with :meth:`CsvRecorder.column` is read back from the file (0.6 s per
column for a 1-h run of 361,000 rows). The run driver keeps the four columns of the summary
(time, y, y_d, u; :mod:`cosim.engine.run`): 32 bytes per row, 11.6 MB for a 1-h run of 361,000
rows, instead of reading them back from the file. They are copied out of each block of rows as it
is flushed (one copy per column and block, none per row); :meth:`CsvRecorder.column` adds the
rows not yet flushed.

Row ``k`` holds the sample at ``t_k = t0 + k h``: the values in effect over ``[t_k, t_(k+1))``
(see :mod:`cosim.engine.fmpy_engine` for which values each algorithm records).

Text of a value (:func:`format_rows`): the rows of a block are formatted together by orjson
(shortest round-trip digits, Ryu's algorithm; about 4.5 us per row of 28 columns against 50 us for
Python's ``repr``, benchmarks in docs/design.md). Its layout differs from ``repr`` in the exponent
only (``0.00001`` for ``1e-05``, ``2.5e-7`` for ``2.5e-07``, ``1e+16`` alike); a row holding a
non-finite value (a faulted input: NaN) is written with ``repr`` (``nan``, ``inf``, ``-inf``).
"""
from __future__ import annotations

import json
import math
import struct
from array import array
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import orjson

__all__ = ["CsvRecorder", "write_summary", "read_result", "format_rows", "plain"]

_NUMPY = orjson.OPT_SERIALIZE_NUMPY


def _finite_rows(a: np.ndarray) -> bytes:
    """CSV lines of the finite 2-D C-contiguous array ``a``, one per row, each ended by a newline."""
    text = orjson.dumps(a, option=_NUMPY)            # b"[[v,v,...],[v,...]]"
    # each row ends at the next "]" (found with memchr); bytes.replace of "],[" would scan the
    # text for a pattern holding "," (in every value): 0.9 us per row of 28 against 0.4
    rows, find, start, last = [], text.find, 2, len(text) - 2
    while True:
        end = find(b"]", start)
        rows.append(text[start:end])
        if end >= last:
            break
        start = end + 3                                  # past "],["
    rows.append(b"")
    return b"\n".join(rows)


def format_rows(values: array | Sequence[float], width: int) -> str:
    """CSV lines of the row-major doubles ``values``, ``width`` per row.

    Parameters
    ----------
    values : array.array of "d" or sequence of float
        ``n * width`` values.
    width : int
        Values per row, >= 1.

    Returns
    -------
    str
        ``n`` lines, each ended by a newline, values joined by commas: each finite value the
        shortest decimal that ``float()`` reads back to the same double; a row holding a
        non-finite value as ``",".join(map(repr, row))``.
    """
    if width < 1 or len(values) % width:
        raise ValueError(f"{len(values)} values do not make rows of width={width!r}")
    n = len(values) // width
    if n == 0:
        return ""
    if isinstance(values, array) and values.typecode == "d":
        a = np.frombuffer(values, dtype=float).reshape(n, width)
    else:
        a = np.ascontiguousarray(values, dtype=float).reshape(n, width)
    bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
    if bad.size == 0:
        return _finite_rows(a).decode("ascii")
    parts, start = [], 0
    for i in bad.tolist():
        if i > start:
            parts.append(_finite_rows(a[start:i]).decode("ascii"))
        parts.append(",".join(map(repr, a[i].tolist())) + "\n")
        start = i + 1
    if start < n:
        parts.append(_finite_rows(a[start:]).decode("ascii"))
    return "".join(parts)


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
        # rows not yet written (at most flush_every), row-major native doubles, packed by one
        # struct call per row (0.5 us for 28 values; array.extend converts each value: 2.5 us)
        self._row = struct.Struct(f"={self._width}d")
        self._block = bytearray(self._row.size * min(self.flush_every, 1024))
        self._pending_rows = 0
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
        k = self._pending_rows
        size = self._row.size
        if (k + 1) * size > len(self._block):   # more than 1024 rows between flushes
            self._block.extend(bytes(len(self._block)))
        try:  # numbers are packed as they are (converted as float() would)
            self._row.pack_into(self._block, k * size, t, *values)
        except (struct.error, TypeError):  # something float() may still read, or not
            self._row.pack_into(self._block, k * size, float(t), *map(float, values))
        self._pending_rows = k + 1
        self._n_rows += 1
        self._last_time = float(t)
        if k + 1 >= self.flush_every:
            self.flush()

    def _pending(self) -> np.ndarray:
        """The rows not yet written, shape (rows, width): a view of the block (short-lived, so
        that the block may grow)."""
        return np.frombuffer(self._block, dtype=float,
                             count=self._pending_rows * self._width).reshape(-1, self._width)

    def flush(self) -> None:
        """Write the rows recorded so far and flush the file."""
        if self._pending_rows:
            block = self._pending()
            self._pending_rows = 0
            for j, kept in self._kept_items:   # the kept columns take their values per block
                kept.frombytes(block[:, j].tobytes())
            text = format_rows(block.ravel(), self._width) if not self._file.closed else ""
            del block
            if text:
                self._file.write(text)
        if not self._file.closed:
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
            j, kept = self._kept[name]
            done = np.array(kept, dtype=float)
            if not self._pending_rows:
                return done
            tail = self._pending()[:, j].copy()
            return np.concatenate([done, tail])   # the rows not yet flushed too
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


def plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars to Python, non-finite floats to None, paths to str (the
    summary here, the study's records in cosim.study)."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_summary(out_dir: Path, summary: dict[str, Any]) -> Path:
    """Write ``DIR/summary.json`` (non-finite floats become ``null``)."""
    path = Path(out_dir) / "summary.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(plain(summary), indent=2, allow_nan=False) + "\n",
                   encoding="utf-8")
    tmp.replace(path)
    return path


def read_result(path: Path, columns=None) -> np.ndarray:
    """Read a ``result.csv`` into a structured array with one field per column.

    ``columns``: the names to read, when not all (those absent from the file are left out; the
    others are not parsed, which makes the read faster).
    """
    path = Path(path)
    if path.is_dir():
        path = path / "result.csv"
    with open(path, encoding="utf-8") as f:
        header = f.readline().rstrip("\n")
    names = [h.strip().strip('"') for h in header.split(",")]
    use = None
    if columns is not None:
        wanted = set(columns)
        use = [j for j, n in enumerate(names) if n in wanted]
        names = [names[j] for j in use]
        if not use:
            raise ValueError(f"{path}: none of the columns {sorted(wanted)} is recorded")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, usecols=use)
    if data.size == 0:
        data = np.zeros((0, len(names)))
    return np.rec.fromarrays([data[:, j] for j in range(len(names))],
                             dtype=[(n, float) for n in names])
