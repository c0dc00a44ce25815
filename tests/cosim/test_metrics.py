"""cosim.engine.metrics: definitions pinned on hand-made signals."""
import math

import numpy as np
import pytest

from cosim.engine import metrics as M


def test_rms_max_chatter_closed_form():
    x = np.array([3.0, -4.0])
    assert M.rms(x) == pytest.approx(math.sqrt(12.5), rel=1e-15)
    assert M.max_abs(x) == 4.0
    assert M.chatter([1.0, 2.0, 0.0]) == pytest.approx(math.sqrt((1 + 4) / 2), rel=1e-15)
    assert M.rms([]) is None and M.max_abs([]) is None and M.chatter([1.0]) is None


def test_recovery_time_semantics():
    t = np.arange(0, 10, 0.5)
    e = np.zeros_like(t)
    e[(t >= 2) & (t < 3.5)] = 1.0   # violation from 2.0 to 3.0 inclusive
    e[t == 4.0] = -0.2              # one more violation at 4.0
    assert M.recovery_time(t, e, 2.0, threshold=0.05) == pytest.approx(2.5)  # first good: 4.5
    assert M.recovery_time(t, e, 5.0, threshold=0.05) == 0.0
    # a violation at the last sample of the interval: not recovered
    assert M.recovery_time(t, e, 2.0, threshold=0.05, t_until=4.5) is None
    # the next event bounds the interval
    assert M.recovery_time(t, e, 2.0, threshold=0.05, t_until=4.0) == pytest.approx(1.5)
    assert M.recovery_times(t, e, [2.0, 4.0]) == [pytest.approx(1.5), pytest.approx(0.5)]


def test_nan_error_never_counts_as_recovered():
    t = np.arange(5.0)
    e = np.array([0.0, np.nan, 0.0, 0.0, 0.0])
    assert M.recovery_time(t, e, 0.0) == 2.0


def test_tracking_metrics_windows_and_from_time():
    h = 0.01
    t = -2.0 + h * np.arange(int(round(62.0 / h)))  # -2 .. 59.99, end of run 60
    e = np.where(t < 0, 10.0, 0.0) + np.where(t >= 40, 0.1, 0.0)
    u = np.where(t < 0, 100.0, 1.0)
    m = M.tracking_metrics(t, e, u, [15.0, -1.0], t_from=0.0, t_end=60.0)
    assert m["samples"] == 6000
    assert m["max_abs_e"] == pytest.approx(0.1)
    assert m["rms_e_last_20s"] == pytest.approx(0.1, rel=1e-12)
    assert m["rms_e_last_50s"] == pytest.approx(0.1 * math.sqrt(20 / 50), rel=1e-12)
    assert m["max_abs_u"] == 1.0  # the commissioning phase t < 0 is excluded
    assert m["chatter_rms_du"] == 0.0
    assert [r["event_time"] for r in m["recovery"]] == [15.0]  # the event before t_from is dropped
    assert m["recovery"][0]["recovery_s"] is None  # |e| = 0.1 at the end of the run
    short = M.tracking_metrics(t[t < 10], e[t < 10], u[t < 10], t_from=0.0, t_end=10.0)
    assert short["rms_e_last_20s"] is None and short["rms_e_last_50s"] is None


def test_tracking_metrics_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="one length"):
        M.tracking_metrics([0.0, 1.0], [0.0], [0.0, 1.0])


def test_pair_samples_aligns_columns_by_their_offsets():
    t = np.arange(6) * 0.1
    y = np.arange(6.0)                 # row k: sample k
    late = np.arange(6.0) - 1.0        # row k: sample k - 1 (a sampled FMU read before its step)
    early = np.arange(6.0) + 1.0       # row k: sample k + 1 (continuous, read after its step)
    ts, (a, b) = M.pair_samples(t, [y, late], [0, -1])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ts, t[:5]) and np.testing.assert_array_equal(a, y[:5])
    ts, (a, b, c) = M.pair_samples(t, [y, late, early], [0, -1, 1])
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(ts, t[1:5])
    ts, (a,) = M.pair_samples(t, [y], [0])
    np.testing.assert_array_equal(a, y) and np.testing.assert_array_equal(ts, t)
    assert M.pair_samples(t[:1], [y[:1]], [-1])[0].size == 0
    with pytest.raises(ValueError):
        M.pair_samples(t, [y], [0, 1])
