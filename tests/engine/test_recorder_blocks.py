"""CsvRecorder's block of pending rows: rows packed per row, columns kept per block."""
from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.engine.recorder import CsvRecorder, read_result


def test_more_rows_between_flushes_than_the_first_block_holds(tmp_path):
    # 2,500 rows with flush_every = 3,000: the pending block grows past its first 1,024 rows;
    # nothing reaches the file before close, every row does after it, and the kept columns hold
    # every row, flushed or not
    rng = np.random.default_rng(7)
    data = rng.standard_normal((2500, 3))
    rec = CsvRecorder(tmp_path, ["a", "b", "c"], flush_every=3000, keep=("time", "b"))
    for k, row in enumerate(data):
        rec.write_row(0.01 * k, row)
    assert (tmp_path / "result.csv").read_text().count("\n") == 1      # the header alone
    np.testing.assert_array_equal(rec.column("b"), data[:, 1])         # from the pending rows
    np.testing.assert_array_equal(rec.column("time"), 0.01 * np.arange(2500))
    rec.close()
    res = read_result(tmp_path)
    np.testing.assert_array_equal(np.column_stack([res["a"], res["b"], res["c"]]), data)
    np.testing.assert_array_equal(rec.column("b"), data[:, 1])         # after the flush
    assert rec.n_rows == 2500 and rec.last_time == 0.01 * 2499


def test_a_refused_row_leaves_nothing_and_kept_columns_stay_aligned(tmp_path):
    rec = CsvRecorder(tmp_path, ["a", "b"], flush_every=4, keep=("a",))
    rec.write_row(0.0, [1.0, 2.0])
    with pytest.raises(ValueError):
        rec.write_row(0.5, [3.0, "not a number"])
    with pytest.raises(TypeError):
        rec.write_row(0.5, [None, 4.0])
    rec.write_row(1.0, [np.float32(0.25), True])          # numbers of other types, as float()
    rec.write_row(2.0, ["1.5", 7])                         # a numeric string, as float() reads it
    assert rec.n_rows == 3 and rec.last_time == 2.0
    np.testing.assert_array_equal(rec.column("a"), [1.0, 0.25, 1.5])
    rec.close()
    lines = (tmp_path / "result.csv").read_text().splitlines()
    assert lines == ['"time","a","b"', "0.0,1.0,2.0", "1.0,0.25,1.0", "2.0,1.5,7.0"]
    assert not any(math.isnan(v) for v in rec.column("a"))
