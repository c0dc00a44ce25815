"""fmu_src/core/discretize.py: scipy's results, from a shipped table for the exact inputs recorded
in it, from scipy for any other input."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from fmu_src.core import discretize


def _inputs():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(5, 5)) * 0.01
    A = rng.normal(size=(6, 6)) * 0.2
    Q = np.outer(rng.normal(size=6), rng.normal(size=6))
    return M, A, Q @ Q.T


@pytest.fixture
def no_table(monkeypatch):
    monkeypatch.setattr(discretize, "_table", {})


def _bits(a) -> bytes:
    return np.asarray(a).tobytes()


def test_without_a_table_every_result_is_scipys(no_table):
    M, A, Q = _inputs()
    assert _bits(discretize.expm(M)) == _bits(scipy.linalg.expm(M))
    assert _bits(discretize.solve_discrete_lyapunov(A, Q)) == \
        _bits(scipy.linalg.solve_discrete_lyapunov(A, Q))


def test_a_recorded_table_serves_its_inputs_exactly_and_nothing_else(no_table, tmp_path,
                                                                     monkeypatch):
    M, A, Q = _inputs()
    with discretize.recording() as entries:
        E = discretize.expm(M)
        P = discretize.solve_discrete_lyapunov(A, Q)
    assert len(entries) == 2
    # a planted result shows which calls the table answers (a real table holds scipy's)
    key = next(k for k in entries if k[0] == "expm")
    planted = dict(entries)
    planted[key] = (entries[key][0], np.full_like(E, 42.0))
    discretize.write_table(planted, tmp_path / "t.npz")
    read = discretize.read_table(tmp_path / "t.npz")
    assert read.keys() == planted.keys()
    for k, (args, result) in read.items():
        assert [_bits(a) for a in args] == [_bits(a) for a in planted[k][0]]
        assert _bits(result) == _bits(planted[k][1])
    monkeypatch.setattr(discretize, "TABLE", tmp_path / "t.npz")
    monkeypatch.setattr(discretize, "_table", None)         # read on the next call
    served = discretize.expm(M.copy())
    assert np.all(served == 42.0)
    served[:] = 0.0                                         # the caller's copy, not the table's
    assert np.all(discretize.expm(M) == 42.0)
    assert _bits(discretize.solve_discrete_lyapunov(A, Q)) == _bits(P)
    # one ulp away, another shape, another dtype, another layout: not the recorded input
    M1 = M.copy()
    M1[0, 0] = np.nextafter(M1[0, 0], 1.0)
    for other in (M1, M[:4, :4].copy(), M.astype(np.float32), np.asfortranarray(M)):
        assert _bits(discretize.expm(other)) == _bits(scipy.linalg.expm(other))


def test_a_missing_table_means_scipy(monkeypatch, tmp_path):
    monkeypatch.setattr(discretize, "TABLE", tmp_path / "absent.npz")
    monkeypatch.setattr(discretize, "_table", None)
    M, _, _ = _inputs()
    assert _bits(discretize.expm(M)) == _bits(scipy.linalg.expm(M))
    assert discretize.read_table(tmp_path / "absent.npz") == {}


def test_the_source_tree_ships_no_table():
    # a table in the source tree would be served to the in-process controller unchecked
    assert not discretize.TABLE.exists()
