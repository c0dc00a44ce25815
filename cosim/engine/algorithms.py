"""Algorithms: how the FMPy engine moves values between instances in one step.

:func:`wiring` batches a plan's connections and recorded variables per instance;
:func:`gauss_seidel_step` prepares one Gauss-Seidel step as a list of calls made once per run;
:func:`transfer_jacobi` and :func:`read_row` make a Jacobi step; :func:`sample_offsets` says, per
recorded column, which sample a row holds under the plan's algorithm (the ordering rules are in
:mod:`cosim.engine.fmpy_engine`).
"""
from __future__ import annotations

import itertools
import operator
from dataclasses import dataclass, field
from typing import Any, Callable

from ..scenarios.binding import Plan, VarRef
from .instance import Batch, FmuInstance

__all__ = ["Wiring", "wiring", "transfer_into", "transfer_jacobi", "read_row",
           "post_step_readers", "early_readers", "sample_offsets", "gauss_seidel_step"]


@dataclass
class Wiring:
    """Per destination instance: the connections feeding it, batched per source."""

    # dst -> list of (src, src batch, dst batch)
    into: dict[str, list[tuple[str, Batch, Batch]]]
    # instance -> batch of its recorded variables, and each column's (instance, index)
    rec: dict[str, Batch]
    rec_pos: list[tuple[str, int]]
    # (src, dst) -> [(position in the batch, cosim.engine.faults.FaultState)]
    faults: dict[tuple[str, str], list] = field(default_factory=dict)

    def deliver(self, src: str, dst: str, vals: list, t: float | None) -> list:
        """The values a destination receives: faulted where the scenario says so."""
        faults = self.faults.get((src, dst))
        if not faults or t is None:
            return vals
        vals = list(vals)
        for pos, state in faults:
            vals[pos] = state.apply(vals[pos], t)
        return vals


def wiring(plan: Plan) -> Wiring:
    into: dict[str, list[tuple[str, Batch, Batch]]] = {}
    pairs: dict[tuple[str, str], tuple[list[VarRef], list[VarRef]]] = {}
    for a, b in plan.connections:
        srcs, dsts = pairs.setdefault((a.instance, b.instance), ([], []))
        srcs.append(a)
        dsts.append(b)
    for (src, dst), (srcs, dsts) in pairs.items():
        into.setdefault(dst, []).append((src, Batch(srcs), Batch(dsts)))
    from .faults import FaultState

    faults: dict[tuple[str, str], list] = {}
    for f in plan.scenario.faults:
        srcs, dsts = pairs[(f.src[0], f.dst[0])]
        pos = [i for i, (a, b) in enumerate(zip(srcs, dsts))
               if (a.instance, a.name) == f.src and (b.instance, b.name) == f.dst][0]
        faults.setdefault((f.src[0], f.dst[0]), []).append((pos, FaultState(f, plan.scenario.step)))
    rec_refs: dict[str, list[VarRef]] = {}
    rec_pos = []
    for _col, r in plan.record:
        lst = rec_refs.setdefault(r.instance, [])
        rec_pos.append((r.instance, len(lst)))
        lst.append(r)
    return Wiring(into, {k: Batch(v) for k, v in rec_refs.items()}, rec_pos, faults)


def transfer_into(fmus: dict[str, FmuInstance], w: Wiring, dst: str, t: float | None) -> None:
    for src, sb, db in w.into.get(dst, ()):
        fmus[dst].set(db, w.deliver(src, dst, fmus[src].get(sb, t), t), t)


def transfer_jacobi(fmus: dict[str, FmuInstance], w: Wiring, t: float | None) -> None:
    staged = [(dst, db, w.deliver(src, dst, fmus[src].get(sb, t), t))
              for dst, lst in w.into.items() for src, sb, db in lst]
    for dst, db, vals in staged:
        fmus[dst].set(db, vals, t)


def read_row(fmus: dict[str, FmuInstance], w: Wiring, t: float) -> list[Any]:
    got = {inst: fmus[inst].get(b, t) for inst, b in w.rec.items()}
    return [got[inst][i] for inst, i in w.rec_pos]


def post_step_readers(plan: Plan) -> set[str]:
    """Gauss-Seidel: the instances whose row values are read after their doStep (they feed an
    FMU later in the order, which consumed those post-step outputs)."""
    pos = {name: i for i, name in enumerate(plan.order)}
    return {a.instance for a, b in plan.connections if pos[b.instance] > pos[a.instance]}


def sample_offsets(plan: Plan) -> dict[str, int]:
    """Per recorded column: row ``k`` holds its value of sample ``t_(k + offset)``.

    An output is read either before its FMU's ``doStep(t_k, h)`` (Jacobi, FMPy's or libcosim's:
    every FMU; Gauss-Seidel: the FMUs not in :func:`post_step_readers`) or after it. A continuous
    output is the value at the time it is read: ``t_k`` before the step (0), ``t_(k+1)`` after it
    (+1). A discrete output (a sampled controller's ``u``, ``y_d``) changes only in a ``doStep``,
    where it takes the sample of the communication point the step starts from: after
    ``doStep(t_k)`` it is the sample of ``t_k`` (0), before it the sample of ``t_(k-1)`` (-1);
    with a sampled controller stepped at h = T/n (:attr:`Plan.rows_per_sample` n > 1), its last
    sample before a sample instant's row is n rows back (-n; the summary's metrics use the sample
    instants' rows only). An input holds what its connection set at ``t_k``, its source's value
    (the source's offset); an unconnected input or a parameter is 0. cosim.engine.metrics.pair_samples
    uses these to pair ``y`` with ``y_d`` of the same sample, whatever the algorithm
    (Gauss-Seidel: all 0).
    """
    post = post_step_readers(plan) if plan.algorithm == "gauss-seidel" else set()
    source = {(b.instance, b.name): a for a, b in plan.connections}

    def offset(r: VarRef) -> int:
        if r.causality == "input":
            src = source.get((r.instance, r.name))
            return 0 if src is None else offset(src)
        if r.causality not in ("output", "local"):
            return 0                                # parameters: constant within the run
        after = r.instance in post
        if r.variability == "continuous":
            return 1 if after else 0
        if r.variability == "discrete":
            return 0 if after else -plan.rows_per_sample
        return 0

    return {column: offset(r) for column, r in plan.record}


def early_readers(plan: Plan, w: Wiring, post: set[str]) -> set[str]:
    """Gauss-Seidel: the instances whose row values, read before their doStep, may as well be read
    at the start of the step: each recorded variable is a parameter, or an output whose declared
    dependencies (FMI 2.0 ModelStructure) include none of the inputs that the step's connections
    set into the instance. Nothing else touches the instance before its doStep, so both reads give
    the same values, and a connection from it then takes them from the one read."""
    early = set()
    for name, batch in w.rec.items():
        if name in post:
            continue
        md = plan.models[name].md
        set_into = {(r.vr, r.type) for _src, _sb, db in w.into.get(name, ()) for r in db.refs}
        deps = {(u.variable.valueReference, u.variable.type): u.dependencies
                for u in getattr(md, "outputs", None) or ()}
        ok = True
        for r in batch.refs:
            if r.causality == "output":
                d = deps.get((r.vr, r.type))
                ok = d is not None and not any((v.valueReference, v.type) in set_into for v in d)
            else:
                ok = r.causality in ("parameter", "calculatedParameter")
            if not ok:
                break
        if ok:
            early.add(name)
    return early


def gauss_seidel_step(fmus: dict[str, FmuInstance], w: Wiring, order: list[str],
                       post: set[str], h: float, recorder: Any,
                       early: set[str] = frozenset()) -> Callable[[float], None]:
    """One Gauss-Seidel step at ``t`` (after the events) as prepared calls, made once per run.

    The calls and the row are those of the loop this replaces: for each FMU in ``order``, its
    inputs from the current outputs of their sources (faulted where the scenario says so), its
    recorded values before its doStep (or after it, for the instances in ``post``), its doStep;
    the row is written as soon as its last value is read (first, with no recorded variables).
    A connection whose source values were all just read for the row, with no set or doStep of
    that instance since, takes them from that read instead of asking the FMU again (FMI 2.0: a
    get does not change the FMU, so it would return the same values). The instances in ``early``
    (:func:`early_readers`) are read for the row at the start of the step; the sets into them do
    not change those values, and the row is still written at the same point of the step.
    """
    ops: list[Callable[[float], None]] = []
    parts: list[Any] = [None] * len(w.rec)  # the recorded values of each instance, this step
    slot = {name: i for i, name in enumerate(w.rec)}
    offsets, at = {}, 0
    for name, batch in w.rec.items():
        offsets[name], at = at, at + len(batch.refs)
    # column -> index in the parts joined (each part in the order of its batch's groups)
    where = {name: {p: k for k, p in enumerate(b.grouped_positions)} for name, b in w.rec.items()}
    pick = [offsets[inst] + where[inst][i] for inst, i in w.rec_pos]
    write_row = recorder.write_row

    fresh: set[str] = set()  # instances whose parts[] are current at this point of the step

    def recorded(src: str, sb: Batch) -> Callable[[float], list[Any]] | None:
        """Read ``sb`` from the values just recorded of ``src``, if they hold all of it."""
        if src not in fresh:
            return None
        known = {(r.vr, r.type): k for k, r in enumerate(w.rec[src].refs)}
        if any((r.vr, r.type) not in known or r.type == "String" for r in sb.refs):
            return None
        i, order = slot[src], where[src]
        index = [order[known[(r.vr, r.type)]] for r in sb.refs]
        if len(index) == 1:
            (k,) = index
            return lambda t: [parts[i][k]]
        return lambda t: [parts[i][k] for k in index]

    def transfer(src: str, sb: Batch, dst: str, db: Batch) -> Callable[[float], None]:
        read = recorded(src, sb) or fmus[src].reader(sb)
        write = fmus[dst].writer(db)
        if (src, dst) in w.faults:
            deliver = w.deliver
            return lambda t: write(deliver(src, dst, read(t), t), t)
        return lambda t: write(read(t), t)

    def record(name: str) -> Callable[[float], None]:
        read, i = fmus[name].reader(w.rec[name], grouped=True), slot[name]

        def get(t):
            parts[i] = read(t)
        return get

    gather = operator.itemgetter(*pick) if len(pick) > 1 else (lambda seq: (seq[pick[0]],))
    chain = itertools.chain.from_iterable

    if len(parts) == 1:
        def row(t):
            write_row(t, gather(parts[0]))
    elif len(parts) == 2:               # two instances recorded (a plant and its controller)
        def row(t):
            write_row(t, gather(parts[0] + parts[1]))
    else:
        def row(t):
            write_row(t, gather(list(chain(parts))))

    if not w.rec:
        ops.append(lambda t: write_row(t, []))
    read_so_far = 0
    first = [name for name in order if name in early and name in w.rec and name not in post]
    for name in first:
        ops.append(record(name))
        fresh.add(name)
    for name in order:
        for src, sb, db in w.into.get(name, ()):
            ops.append(transfer(src, sb, name, db))
            if name not in first:
                fresh.discard(name)
        for when in ("pre", "post"):
            if when == "post":
                ops.append(fmus[name].stepper(h))
                fresh.discard(name)
            if name in w.rec and (name in post) == (when == "post"):
                if name not in first:
                    ops.append(record(name))
                    fresh.add(name)
                read_so_far += 1
                if read_so_far == len(w.rec):
                    ops.append(row)

    def step(t):
        for op in ops:
            op(t)
    return step
