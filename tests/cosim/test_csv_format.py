"""The compiled CSV row formatter (cosim/_csv.c) writes every double exactly as Python's repr, so
result.csv is the same file with it and without it (NFBC_KERNEL=0 or no compiler)."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from array import array
from pathlib import Path

import numpy as np
import pytest

from cosim.engine import recorder
from cosim.engine.recorder import CsvRecorder, format_rows

REPO = Path(__file__).resolve().parents[2]

needs_formatter = pytest.mark.skipif(recorder._compiled_formatter() is None,
                                     reason="no C compiler: the compiled formatter is unavailable")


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


@needs_formatter
def test_every_double_is_written_as_repr():
    values = _doubles()
    text = format_rows(array("d", values.tolist()), 1)
    got = text.split("\n")
    assert got[-1] == "" and len(got) == len(values) + 1
    expected = [repr(v) for v in values.tolist()]
    bad = [(e, g) for e, g in zip(expected, got) if e != g]
    assert not bad, bad[:10]


@needs_formatter
def test_rows_are_joined_by_commas_and_ended_by_newlines():
    rng = np.random.default_rng(5)
    data = rng.standard_normal((37, 29)) * 10.0 ** rng.integers(-12, 12, (37, 29))
    text = format_rows(array("d", data.ravel().tolist()), 29)
    assert text == "".join(",".join(map(repr, row)) + "\n" for row in data.tolist())
    assert format_rows(array("d"), 3) == ""
    with pytest.raises(ValueError, match="width=4"):
        format_rows(array("d", [1.0] * 6), 4)


def test_the_tables_are_the_powers_of_five_they_claim():
    source = (REPO / "cosim" / "_csv.c").read_text()

    def table(name):
        body = re.search(rf"{name}\[(\d+)\]\[2\] = \{{(.*?)\n\}};", source, re.S)
        rows = re.findall(r"\{ (\d+)u, (\d+)u \}", body.group(2))
        assert len(rows) == int(body.group(1))
        return [int(lo) + (int(hi) << 64) for lo, hi in rows]

    for i, v in enumerate(table("POW5_INV_SPLIT")):
        p5 = 5 ** i
        assert v == (1 << (p5.bit_length() - 1 + 125)) // p5 + 1, i
    for i, v in enumerate(table("POW5_SPLIT")):
        p5 = 5 ** i
        shift = p5.bit_length() - 125
        assert v == (p5 >> shift if shift >= 0 else p5 << -shift), i


_WRITE = """
import sys, numpy as np
from cosim.engine.recorder import CsvRecorder, _compiled_formatter
rng = np.random.default_rng(9)
data = rng.standard_normal((250, 6)) * 10.0 ** rng.integers(-9, 9, (250, 6))
data[3, 2] = np.nan
with CsvRecorder(sys.argv[1], [f"c{j}" for j in range(5)], flush_every=40) as rec:
    for row in data.tolist():
        rec.write_row(row[0], row[1:])
print(_compiled_formatter() is not None)
"""


def test_result_csv_is_the_same_file_with_and_without_the_formatter(tmp_path):
    files = {}
    for flag in ("1", "0"):
        out = tmp_path / flag
        env = {**os.environ, "NFBC_KERNEL": flag}
        run = subprocess.run([sys.executable, "-c", _WRITE, str(out)], cwd=REPO, env=env,
                             capture_output=True, text=True, check=True)
        files[flag] = ((out / "result.csv").read_bytes(), run.stdout.strip())
    assert files["0"][1] == "False"
    assert files["1"][0] == files["0"][0]
    lines = files["0"][0].decode().split("\n")
    assert len(lines) == 1 + 250 + 1 and lines[-1] == ""


def test_python_fallback_formats_as_repr(monkeypatch):
    monkeypatch.setattr(recorder, "_formatter", [None])
    data = [0.1, -0.0, float("nan"), 1e22, 5e-324, 2.0, 1 / 3, -1e-5]
    assert format_rows(array("d", data), 4) == (",".join(map(repr, data[:4])) + "\n"
                                                + ",".join(map(repr, data[4:])) + "\n")


def test_recorder_rows_with_the_fallback_equal_the_compiled_ones(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    data = rng.standard_normal((130, 4)).tolist()

    def write(directory):
        with CsvRecorder(directory, ["a", "b", "c"], flush_every=50) as rec:
            for row in data:
                rec.write_row(row[0], row[1:])
        return (directory / "result.csv").read_text()

    compiled = write(tmp_path / "compiled")
    monkeypatch.setattr(recorder, "_formatter", [None])
    assert write(tmp_path / "python") == compiled
    assert compiled.count("\n") == 131
    assert compiled.split("\n")[1].split(",") == [repr(v) for v in data[0]]


@needs_formatter
def test_the_formatter_refuses_buffers_smaller_than_the_rows():
    import ctypes

    fn = recorder._compiled_formatter()
    values = array("d", [1.0, -2.5e-300, 3.0, 4.0])
    address, n = values.buffer_info()
    out = ctypes.create_string_buffer(2 * (25 * 2 + 1))
    assert fn(address, n, 2, 2, out, len(out)) == len("1.0,-2.5e-300\n3.0,4.0\n")
    assert fn(address, n, 3, 2, out, len(out)) == -1          # more rows than values
    assert fn(address, n, 2, 2, out, len(out) - 1) == -1      # a buffer too short for the worst
    assert fn(address, n, 2, 0, out, len(out)) == -1
    assert fn(address, n, -1, 2, out, len(out)) == -1
    assert fn(address, n, 2, 2**62, out, len(out)) == -1      # sizes that overflow
