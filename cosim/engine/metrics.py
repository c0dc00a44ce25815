"""Tracking metrics of a closed-loop run, as pure functions of sampled arrays.

Symbols (sampled at the communication points ``t_k = t0 + k h``)::

    time : t_k        [s]
    e    : y_k - y_d,k  tracking error  [rad]
    u    : u_k        control held over [t_k, t_(k+1))  [N.m]

Definitions used throughout the project (``summary.json``, tests, figures):

- RMS and max of ``|e|`` over a window ``t_k >= t_from``;
- "last T s": the rows with ``t_k >= t_end - T``, where ``t_end`` is the end of the run (the stop
  time, i.e. the end of the last recorded hold interval); ``None`` when the run is shorter than T;
- chatter: the RMS of ``u_k - u_(k-1)`` over the window;
- recovery after an event at ``t_e``: ``t_r - t_e`` where ``t_r`` is the first sample from which
  ``|e| < threshold`` holds at every sample up to the next event (or the end of the run);
  ``0.0`` if ``|e|`` never reaches the threshold in that interval, ``None`` if it has not settled
  by the end of the interval.

Pairing: every figure pairs values of the same sample. A row of ``result.csv`` holds each FMU's
values as the master read them at ``t_k``, and with the Jacobi algorithm (FMPy's or libcosim's) a
sampled controller's outputs are read before its step from ``t_k``, i.e. its sample of ``t_(k-1)``:
row ``k`` holds ``y(t_k)`` beside ``y_d`` and ``u`` of ``t_(k-1)``. :func:`pair_samples` takes
each column's offset (row ``k`` holds sample ``t_(k + offset)``; ``cosim.engine.algorithms.sample_offsets``)
and returns the columns aligned on their samples.

All functions take plain sequences or numpy arrays and never mutate them.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "rms",
    "max_abs",
    "chatter",
    "recovery_time",
    "recovery_times",
    "tracking_metrics",
    "pair_samples",
]

_TIME_EPS = 1e-9


def rms(x: Sequence[float] | np.ndarray) -> float | None:
    """Root mean square of ``x``; ``None`` for an empty array."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return None
    return float(np.sqrt(np.mean(a * a)))


def max_abs(x: Sequence[float] | np.ndarray) -> float | None:
    """Largest absolute value of ``x``; ``None`` for an empty array."""
    a = np.asarray(x, dtype=float)
    if a.size == 0:
        return None
    return float(np.max(np.abs(a)))


def chatter(u: Sequence[float] | np.ndarray) -> float | None:
    """RMS of the change ``u_k - u_(k-1)``; ``None`` with fewer than two samples."""
    a = np.asarray(u, dtype=float)
    if a.size < 2:
        return None
    return rms(np.diff(a))


def recovery_time(
    time: Sequence[float] | np.ndarray,
    e: Sequence[float] | np.ndarray,
    t_event: float,
    threshold: float = 0.05,
    t_until: float | None = None,
) -> float | None:
    """Time after ``t_event`` until ``|e| < threshold`` holds for good (up to ``t_until``).

    Parameters
    ----------
    time, e : array, shape (n,)
        Sample times [s] and tracking error [rad].
    t_event : float
        Time of the event [s].
    threshold : float
        Error bound [rad].
    t_until : float, optional
        End of the interval considered (exclusive), e.g. the next event; default: end of data.

    Returns
    -------
    float or None
        Seconds from ``t_event`` to the first sample after the last violation; ``0.0`` if no sample
        in the interval violates the bound; ``None`` if the last sample of the interval violates it
        or the interval holds no sample.
    """
    t = np.asarray(time, dtype=float)
    err = np.abs(np.asarray(e, dtype=float))
    mask = t >= t_event - _TIME_EPS
    if t_until is not None:
        mask &= t < t_until - _TIME_EPS
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return None
    bad = idx[~(err[idx] < threshold)]  # NaN counts as a violation
    if bad.size == 0:
        return 0.0
    last_bad = bad[-1]
    if last_bad == idx[-1]:
        return None
    # rounded to 1 ns: t_k - t_event carries the round-off of t_k = t0 + k h
    return round(float(t[last_bad + 1] - t_event), 9)


def recovery_times(
    time: Sequence[float] | np.ndarray,
    e: Sequence[float] | np.ndarray,
    event_times: Sequence[float],
    threshold: float = 0.05,
) -> list[float | None]:
    """:func:`recovery_time` for each event, each interval ending at the next (distinct) event."""
    ordered = sorted(set(float(x) for x in event_times))
    out = {}
    for i, te in enumerate(ordered):
        t_next = ordered[i + 1] if i + 1 < len(ordered) else None
        out[te] = recovery_time(time, e, te, threshold, t_next)
    return [out[float(te)] for te in event_times]


def tracking_metrics(
    time: Sequence[float] | np.ndarray,
    e: Sequence[float] | np.ndarray,
    u: Sequence[float] | np.ndarray,
    event_times: Sequence[float] = (),
    *,
    threshold: float = 0.05,
    t_from: float | None = None,
    t_end: float | None = None,
    windows: Sequence[float] = (20.0, 50.0),
) -> dict[str, Any]:
    """All summary metrics of one run.

    Parameters
    ----------
    time, e, u : array, shape (n,)
        Sample times [s], tracking error y - y_d [rad], control [N.m].
    event_times : sequence of float
        Times of the parameter events [s]; those before ``t_from`` are ignored.
    threshold : float
        Error bound of the recovery time [rad].
    t_from : float, optional
        Start of the evaluated window (e.g. 0 to skip a commissioning phase); default: first sample.
    t_end : float, optional
        End of the run [s] for the "last T s" windows; default: last sample time.
    windows : sequence of float
        Lengths T of the trailing windows [s].

    Returns
    -------
    dict
        ``rms_e, max_abs_e, rms_e_last_<T>s, max_abs_e_last_<T>s, max_abs_u, chatter_rms_du,
        recovery`` (a list of ``{"event_time", "recovery_s"}``), plus ``t_from``, ``t_end``,
        ``threshold`` and ``samples``. Values are ``None`` where undefined.
    """
    t = np.asarray(time, dtype=float)
    err = np.asarray(e, dtype=float)
    uu = np.asarray(u, dtype=float)
    if not (t.shape == err.shape == uu.shape) or t.ndim != 1:
        raise ValueError(
            "time, e and u must be 1-D arrays of one length, "
            f"got {t.shape}, {err.shape}, {uu.shape}"
        )
    if t.size == 0:
        start = t_from
    else:
        start = float(t[0]) if t_from is None else float(t_from)
    end = (float(t[-1]) if t.size else None) if t_end is None else float(t_end)
    sel = t >= start - _TIME_EPS if start is not None else np.ones(t.shape, bool)
    ts, es, us = t[sel], err[sel], uu[sel]

    out: dict[str, Any] = {
        "t_from": start,
        "t_end": end,
        "threshold": threshold,
        "samples": int(ts.size),
        "rms_e": rms(es),
        "max_abs_e": max_abs(es),
    }
    for w in windows:
        key = f"{w:g}s"
        if end is None or start is None or end - start < w - _TIME_EPS:
            out[f"rms_e_last_{key}"] = None
            out[f"max_abs_e_last_{key}"] = None
            continue
        m = ts >= end - w - _TIME_EPS
        out[f"rms_e_last_{key}"] = rms(es[m])
        out[f"max_abs_e_last_{key}"] = max_abs(es[m])
    out["max_abs_u"] = max_abs(us)
    out["chatter_rms_du"] = chatter(us)
    evs = [float(x) for x in event_times if start is None or float(x) >= start - _TIME_EPS]
    rec = recovery_times(ts, es, evs, threshold)
    out["recovery"] = [{"event_time": te, "recovery_s": r} for te, r in zip(evs, rec)]
    return out


def pair_samples(
    time: Sequence[float] | np.ndarray,
    columns: Sequence[Sequence[float] | np.ndarray],
    offsets: Sequence[int],
) -> tuple[np.ndarray, list[np.ndarray]]:
    """The columns re-indexed by sample: entry ``j`` of each is its value of sample ``t_j``.

    Parameters
    ----------
    time : array, shape (n,)
        The row times ``t_k``.
    columns : sequence of arrays, each shape (n,)
        Recorded columns.
    offsets : sequence of int
        Per column: row ``k`` holds its value of sample ``t_(k + offset)`` (0: the row's own
        sample; -1: the previous sample, as a sampled FMU read before its step).

    Returns
    -------
    time : ndarray
        ``t_j`` for the samples every column holds (those at the ends that some column did not
        record are left out: with an offset of -1, the last row's sample).
    columns : list of ndarray
        The columns at those samples.
    """
    t = np.asarray(time, dtype=float)
    cols = [np.asarray(c, dtype=float) for c in columns]
    if len(cols) != len(offsets) or any(c.shape != t.shape for c in cols) or t.ndim != 1:
        raise ValueError("pair_samples: one offset per column, every column as long as time")
    n = t.size
    lo = max([0, *offsets])
    hi = min([n, *(n + d for d in offsets)])       # samples j in [lo, hi)
    if hi <= lo:
        return t[:0], [c[:0] for c in cols]
    return t[lo:hi], [c[lo - d:hi - d] for c, d in zip(cols, offsets)]
