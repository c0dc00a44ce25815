"""result.csv's text (cosim.engine.recorder.format_rows): every double is written as the shortest
decimal that reads back to it bit for bit, with the same digits as Python's repr (the format of
result.csv before orjson wrote it; only the exponent's layout differs), non-finite values as repr."""
from __future__ import annotations

import math
import re
from array import array

import numpy as np
import pytest

from cosim.engine.recorder import CsvRecorder, format_rows


def _doubles() -> np.ndarray:
    rng = np.random.default_rng(2024)
    n = 60_000
    parts = [
        rng.integers(0, 2**64, n, dtype=np.uint64).view(np.float64),       # any bit pattern
        rng.standard_normal(n) * 10.0 ** rng.integers(-30, 30, n),         # 60 decades
        rng.integers(-10**7, 10**7, n).astype(float),                       # integers
        np.array([round(v, int(d)) for v, d in zip(rng.uniform(-1e3, 1e3, n // 4),
                                                   rng.integers(0, 9, n // 4))]),
        np.array([float(f"{m}e{e}") for m, e in zip(rng.integers(1, 10**6, n // 4),
                                                     rng.integers(-330, 310, n // 4))]),
        np.array([2.0 ** e for e in range(-1074, 1024)]),
        np.array([float(f"1e{e}") for e in range(-323, 309)]),
        np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 5e-324, -5e-324,
                  1.7976931348623157e308, 2.2250738585072014e-308, 2.225073858507201e-308,
                  0.1, 0.2, 0.3, 1 / 3, 1e16, 1e15, 9999999999999998.0, 1e-4, 1e-5, 1.5e-5,
                  1e22, 1e23, 9007199254740993.0, 123456789012345680.0, 0.01, 100.0]),
    ]
    nice = np.array([float(f"{m}e{e}") for m in range(1, 120) for e in range(-20, 20)])
    parts += [np.nextafter(nice, np.inf), np.nextafter(nice, -np.inf)]
    return np.concatenate(parts)


def _digits(text: str) -> tuple[str, str, int]:
    """(sign, significant digits, decimal exponent of the first digit) of a number's text."""
    m = re.fullmatch(r"(-?)(\d+)(?:\.(\d*))?(?:e([+-]?\d+))?", text)
    assert m, text
    sign, whole, frac, exp = m.group(1), m.group(2), m.group(3) or "", int(m.group(4) or 0)
    digits = (whole + frac).lstrip("0")
    lead = len(whole) - (len(whole + frac) - len((whole + frac).lstrip("0")))
    return sign, digits.rstrip("0") or "0", exp + lead if digits else 0


def _bits(values) -> np.ndarray:
    return np.asarray(values, dtype=float).view(np.int64)


def test_every_double_reads_back_bit_for_bit_with_the_digits_of_repr():
    values = _doubles()
    text = format_rows(array("d", values.tolist()), 1)
    got = text.split("\n")
    assert got[-1] == "" and len(got) == len(values) + 1
    got = got[:-1]
    # against the old format (repr): the same doubles, compared exactly (|difference| = 0, NaN's
    # bits included where repr kept them: repr writes every NaN as nan)
    fin = np.isfinite(values)
    np.testing.assert_array_equal(_bits([float(g) for g in got])[fin], _bits(values)[fin])
    old = [repr(v) for v in values.tolist()]
    np.testing.assert_array_equal(_bits([float(g) for g in got])[fin],
                                  _bits([float(o) for o in old])[fin])
    bad = [(o, g) for o, g, f in zip(old, got, fin) if (_digits(o) != _digits(g) if f else o != g)]
    assert not bad, bad[:10]
    assert {"nan", "inf", "-inf"} <= set(got)
    assert "0.00001" in got and "1e+16" in got          # the layout that differs from repr


def test_rows_are_joined_by_commas_and_ended_by_newlines():
    rng = np.random.default_rng(5)
    data = rng.standard_normal((37, 29)) * 10.0 ** rng.integers(-12, 12, (37, 29))
    text = format_rows(array("d", data.ravel().tolist()), 29)
    lines = text.split("\n")
    assert lines[-1] == "" and len(lines) == 38
    fields = [line.split(",") for line in lines[:-1]]
    assert all(len(f) == 29 for f in fields)
    np.testing.assert_array_equal(_bits([[float(v) for v in f] for f in fields]), _bits(data))
    assert [[_digits(v) for v in f] for f in fields] == \
        [[_digits(repr(v)) for v in row] for row in data.tolist()]
    assert format_rows(data.ravel().tolist(), 29) == text         # a list gives the same text
    assert format_rows(array("d"), 3) == ""
    with pytest.raises(ValueError, match="width=4"):
        format_rows(array("d", [1.0] * 6), 4)
    with pytest.raises(ValueError, match="width=0"):
        format_rows(array("d", [1.0] * 6), 0)


def test_rows_with_a_non_finite_value_are_written_as_repr():
    data = [0.1, -0.0, float("nan"), 1e22, 5e-324, 2.0, 1 / 3, -1e-5, math.inf, 1.0, -math.inf, 2.5]
    text = format_rows(array("d", data), 4)
    assert text == ("0.1,-0.0,nan,1e+22\n"
                    "5e-324,2.0,0.3333333333333333,-0.00001\n"
                    "inf,1.0,-inf,2.5\n")


_WRITE_ROWS = 250


def test_recorder_rows_read_back_to_the_values_written(tmp_path):
    rng = np.random.default_rng(9)
    data = rng.standard_normal((_WRITE_ROWS, 6)) * 10.0 ** rng.integers(-9, 9, (_WRITE_ROWS, 6))
    data[3, 2] = np.nan
    with CsvRecorder(tmp_path, [f"c{j}" for j in range(5)], flush_every=40) as rec:
        for row in data.tolist():
            rec.write_row(row[0], row[1:])
    text = (tmp_path / "result.csv").read_text()
    lines = text.split("\n")
    assert len(lines) == 1 + _WRITE_ROWS + 1 and lines[-1] == ""
    back = np.array([[float(v) for v in line.split(",")] for line in lines[1:-1]])
    np.testing.assert_array_equal(np.isnan(back), np.isnan(data))
    fin = ~np.isnan(data)
    np.testing.assert_array_equal(_bits(back)[fin], _bits(data)[fin])
    assert lines[4] == ",".join(map(repr, data[3].tolist()))
    assert "".join(line + "\n" for line in lines[1:-1]) == \
        format_rows(array("d", data.ravel().tolist()), 6)
