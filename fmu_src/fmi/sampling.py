"""The sample clock of a sampled controller FMU: which samples a communication step takes.

A sampled controller (period ``T``) is stepped by a master whose communication points need not be
its sample instants. The instants are the master's times ``t0 + j T`` (``t0`` the start time of
``fmi2SetupExperiment``, ``j = 0, 1, ...``). For ``fmi2DoStep(t, h)``, with ``k`` samples taken so
far, :meth:`SampleClock.plan` says:

* ``bridge``: the instants passed by the previous step(s) (strictly between two communication
  points), to be bridged now, before anything else; their ``y`` is interpolated linearly between
  the communication points around them (:func:`interpolate`);
* ``take``: whether ``t`` is a sample instant (within a relative ``1e-9`` of ``T``): the input ``y``
  at ``t`` is then that sample's measurement and the new ``u`` is held from ``t`` on; a step that
  starts between sample instants holds ``u`` (nothing is computed);
* ``coarse``: how many sample periods the step spans when it ends on a later sample instant
  (``h = n T`` from an instant, n >= 2), else 0.

Refused (ValueError naming ``T``, ``h`` and what would work): a step that passes a sample instant
and ends between two, and a step that does not start where the previous one ended. Where a step
starts within the sample periods is carried from step to step (:meth:`SampleClock.plan`), so a
master that sums its steps (and drifts from ``t0 + j T`` over a long run) is served as well as one
that multiplies them. Any step that ends on or before the next sample instant is accepted, so any
sequence of steps that reaches every instant works (``h = T / n`` for any whole ``n``, or variable steps), with the same samples as
``h = T``: the results at the sample instants are the same bits.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SampleClock", "StepPlan", "SampledSlave", "interpolate", "REL_TOL"]

REL_TOL = 1e-9        # a time within REL_TOL * T of a sample instant is on it
_EPS = 2.0 ** -52


@dataclass(frozen=True)
class StepPlan:
    """What one ``fmi2DoStep`` does (see the module docstring)."""

    bridge: int          # sample instants passed by the previous step, bridged before anything else
    take: bool           # a sample is taken at the step's start
    coarse: int          # for a step ending on a later instant: the instants it passes + 1 (n of
    #                      h = n T); 0 for a step ending on or before the next instant


# the plans of a step that ends on or before the next instant, bridging nothing (nearly every step)
_PLAIN = {True: StepPlan(0, True, 0), False: StepPlan(0, False, 0)}


class SampleClock:
    """Sample instants ``t0 + j T`` in the master's time.

    Parameters
    ----------
    T : float  [s]   sample period (> 0)
    t0 : float [s]   the master's start time (``fmi2SetupExperiment``)
    """

    def __init__(self, T: float, t0: float):
        if not (math.isfinite(T) and T > 0):
            raise ValueError(f"sample period T={T!r}: must be finite and > 0")
        if not math.isfinite(t0):
            raise ValueError(f"start time {t0!r}: must be finite")
        self.T, self.t0 = float(T), float(t0)
        # the step size whose step from a sample instant, with every earlier instant taken, ends
        # on the next one (the plan of nearly every step): its plan is computed once
        self._h_one_period: float | None = None

    def instant(self, j: int) -> float:
        """The master's time of sample ``j``."""
        return self.t0 + j * self.T

    def plan(self, h: float, k: int, pos: tuple[int, float]) -> tuple[StepPlan, tuple[int, float]]:
        """The plan of a step of ``h`` after ``k`` samples, and the position at its end.

        ``pos = (j, f)``: the step starts ``f`` sample periods (0 <= f < 1) after instant ``j``.
        Positions are carried from step to step (not recomputed from the master's absolute
        time), so a master that sums its steps, and drifts from ``t0 + j T`` over a long run,
        still lands on the instants: only the steps within one period are summed.

        Raises
        ------
        ValueError
            The step is refused; the message names ``T``, ``h`` and what would work.
        """
        j, f = pos
        if h == self._h_one_period and f == 0.0 and j == k:   # as computed below, for this h
            return _PLAIN[True], (j + 1, 0.0)
        T = self.T
        if not (math.isfinite(h) and h > 0):
            raise ValueError(f"communication step h={h!r}: must be finite and > 0")
        on = f <= REL_TOL
        first = j if on else j + 1             # first instant at or after the step's start
        take = on and j >= k
        bridge = max(0, first - k)             # instants passed by earlier steps, not yet taken
        nxt = first + 1 if take else max(first, k)
        end = (0.0 if on else f) + h / T       # the step's end, in periods after instant j
        tol = REL_TOL * max(1.0, end)
        beyond = end - (nxt - j)               # periods past the next instant
        if beyond <= tol:
            new = (nxt, 0.0) if beyond >= -tol else (j, end)
            if f == 0.0 and j == k and new == (j + 1, 0.0):   # depends on h (and T) alone
                self._h_one_period = h
            return (StepPlan(bridge, take, 0) if bridge else _PLAIN[take]), new
        whole = round(end)
        if abs(end - whole) <= tol:
            return StepPlan(bridge, take, j + whole - nxt + 1), (j + whole, 0.0)
        limit = (nxt - j - (0.0 if on else f)) * T
        raise ValueError(
            f"communication step h={h!r} passes the sample instant t={self.instant(nxt)!r} of the "
            f"sample period T={T!r} and ends between sample instants: a step must end on or "
            f"before the next sample instant (here h <= {limit:.9g}; h = T/n for a whole n, e.g. "
            f"{T / 2!r}, or h = T) or on a later one (h = n T from a sample instant, open loop "
            f"only: closed-loop control needs h <= T)")


def interpolate(t_a: float, y_a: float, t_b: float, y_b: float, t: float) -> float:
    """``y`` at ``t`` on the line through ``(t_a, y_a)`` and ``(t_b, y_b)`` (NaN if either is)."""
    if t_b == t_a:
        return y_b
    w = (t - t_a) / (t_b - t_a)
    return y_a + (y_b - y_a) * w


class SampledSlave:
    """What the project's sampled controller FMUs share (mixed into a ProjectSlave subclass).

    The slave keeps ``start_time`` (from ``fmi2SetupExperiment``), ``point`` (``(t, y, y_ref)`` of
    the last communication point) and ``clock_pos`` (where in the sample periods it is) in its
    ``state_attributes``, calls :meth:`_reset_clock` in ``initialize()``, and in
    ``advance(t, h)`` calls :meth:`_plan` first (before any other check, so that a refused step
    says why) and :meth:`_take_samples` last, to advance its controller state and commit.
    """

    start_time: float = 0.0
    point: tuple | None = None
    clock_pos: tuple = (0, 0.0)
    _clock: SampleClock | None = None
    _warned_coarse: bool = False
    _next_pos: tuple = (0, 0.0)

    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        super().setup_experiment(start_time, stop_time, tolerance)
        self.start_time = float(start_time)

    def _reset_clock(self) -> None:
        self.point, self.clock_pos = None, (0, 0.0)

    def _plan(self, T: float, t: float, h: float, k: int) -> StepPlan:
        clock = self._clock
        if clock is None or clock.T != T or clock.t0 != self.start_time:
            clock = self._clock = SampleClock(T, self.start_time)
        expected = self.time
        if not abs(t - expected) <= REL_TOL * T + 8.0 * _EPS * (abs(t) + abs(expected)):
            raise ValueError(f"fmi2DoStep(t={t!r}) does not start where the previous step ended "
                             f"(t={expected!r}); communication points must follow each other")
        plan, self._next_pos = clock.plan(h, k, self.clock_pos)
        return plan

    def _take_samples(self, plan: StepPlan, state, t: float, y: float, y_ref, step, bridge, copy):
        """Advance ``state`` by ``plan``; returns the new state (``state`` itself, advanced in place
        by ``step``, when nothing is bridged; else a copy, so that a failure leaves ``state``).

        ``step(state, y, y_ref, after_gap)`` takes a sample, ``bridge(state, y, y_ref)`` bridges
        one with the interpolated values, ``copy(state)`` copies a state; both work in place and
        leave the state as it was when they raise.
        """
        if plan.bridge:
            work = copy(state)
            t_a, y_a, r_a = self.point
            for _ in range(plan.bridge):
                t_j = self._clock.instant(work.k)
                r_j = None if y_ref is None or r_a is None else interpolate(t_a, r_a, t, y_ref, t_j)
                bridge(work, interpolate(t_a, y_a, t, y, t_j), r_j)
            if plan.take:
                step(work, y, y_ref, True)
            state = work
        elif plan.take:
            step(state, y, y_ref, False)
        self.point, self.clock_pos = (t, y, y_ref), self._next_pos
        return state

    def _warn_coarse(self, plan: StepPlan, h: float, T: float) -> None:
        """Log once, at warning level, that a step of ``n T`` runs the controller open loop."""
        if plan.coarse and not self._warned_coarse:
            from pythonfmu.enums import Fmi2Status

            self._warned_coarse = True
            self.log(f"communication step h={h!r} is {plan.coarse} sample periods (T={T!r}): the "
                     f"controller runs open loop -- it takes y at the communication points only, "
                     f"interpolates it linearly over the {plan.coarse - 1} samples between them "
                     f"(no identification there) and u is held over the whole step. Closed-loop "
                     f"control needs h <= T (h = T/n, or variable steps reaching every sample "
                     f"instant t0 + j T); measured with the default configuration, the loop "
                     f"diverges within 1.4 s at h = 2 T", Fmi2Status.warning)
