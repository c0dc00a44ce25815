"""Binding a :class:`~cosim.scenarios.schema.Scenario` to its FMUs' model descriptions: every
``instance.variable`` resolved to a :class:`VarRef`, connections, start values and events checked
against causality, variability and type, the recorded columns named, the stepping order derived;
the result is a :class:`Plan`, which the engines execute."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .fmu_files import ModelInfo, read_model
from .ordering import gauss_seidel_order, steps_before_consumers
from .schema import Scenario, ScenarioError

__all__ = ["VarRef", "ScheduledEvent", "Plan", "bind", "fits"]


@dataclass(frozen=True)
class VarRef:
    """A variable of one instance, resolved against its model description."""

    instance: str
    name: str
    vr: int
    type: str  # "Real", "Integer", "Boolean", "String", "Enumeration"
    causality: str
    variability: str

    @property
    def qualified(self) -> str:
        return f"{self.instance}.{self.name}"



@dataclass(frozen=True)
class ScheduledEvent:
    """An event placed on the grid: applied at step ``k`` (time ``t_applied = t0 + k h``)."""

    k: int
    time: float
    t_applied: float
    target: VarRef
    value: Any


@dataclass(frozen=True)
class Plan:
    """A scenario bound to its FMUs: everything an engine needs, nothing it has to look up."""

    scenario: Scenario
    algorithm: str
    models: dict[str, ModelInfo]
    order: tuple[str, ...]
    connections: tuple[tuple[VarRef, VarRef], ...]
    start: tuple[tuple[VarRef, Any], ...]
    events: tuple[ScheduledEvent, ...]
    record: tuple[tuple[str, VarRef], ...]
    notes: tuple[str, ...] = field(default=())
    # samples per communication step of the looped sampled controller (h = T/n: n; else 1): the
    # summary's metrics pair y and y_d at its sample instants, every n-th row
    rows_per_sample: int = 1

    @property
    def columns(self) -> list[str]:
        return [c for c, _ in self.record]

    @property
    def instances(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.scenario.fmus)



_PY_TYPES = {"Real": "number", "Integer": "integer", "Enumeration": "integer",
             "Boolean": "boolean", "String": "string"}


def fits(fmi_type: str, value: Any) -> bool:
    """Can ``value`` (a TOML number, boolean or string) be set on a variable of ``fmi_type``?"""
    t = fmi_type
    return (
        (t == "Real" and isinstance(value, (int, float)) and not isinstance(value, bool))
        or (t in ("Integer", "Enumeration") and isinstance(value, int)
            and not isinstance(value, bool))
        or (t == "Boolean" and isinstance(value, bool))
        or (t == "String" and isinstance(value, str))
    )


def _coerce(ctx: str, ref: VarRef, value: Any) -> Any:
    t = ref.type
    if not fits(t, value):
        raise ScenarioError(f"{ctx}: {ref.qualified} is {t}, so its value must be "
                            f"{'a' if t != 'Integer' else 'an'} {_PY_TYPES.get(t, t)}, "
                            f"got {value!r}")
    return float(value) if t == "Real" else value


def _check_sampled_controllers(ctx, sc, models, by_name, start, conns) -> int:
    """Refuse a communication step a sampled controller in a loop cannot be stepped with; return
    the communication steps per sample period (``T / h``, 1 without such a controller).

    A sampled controller (an FMU with a fixed parameter ``T`` [s] and an output
    ``tracking_start``: the project's controllers, fmu_src/sampling.py) takes samples at the
    instants ``start_time + j T``. A fixed step must reach each of them, ``h = T / n``; a step that
    does not divide ``T`` is refused by the FMU at the first step passing an instant, and a step of
    ``n T`` runs it open loop (y interpolated, u held; it warns), which in a feedback loop diverges
    (docs/fmu-hosting.md). Both are refused here, before anything runs.
    """
    looped = {a.instance for a, _ in conns} & {b.instance for _, b in conns}
    rows_per_sample = 1
    for inst in sorted(looped):
        vars_ = by_name[inst]
        v = vars_.get("T")
        if (v is None or "tracking_start" not in vars_ or v.causality != "parameter"
                or v.type != "Real"):
            continue
        T = next((float(val) for r, val in start if r.instance == inst and r.name == "T"),
                 float(v.start))
        h = sc.step
        n = T / h
        if abs(n - round(n)) <= 1e-9 * max(n, 1.0) and round(n) >= 1:
            rows_per_sample = max(rows_per_sample, int(round(n)))
            continue
        if h > T:
            raise ScenarioError(
                f"{ctx}: step h={h:g} s is longer than the sample period T={T:g} s of "
                f"'{inst}' ({models[inst].path.name}), which is in a feedback loop: closed-loop "
                f"control needs h <= T, with h = T/n (e.g. {T:g}, {T / 2:g}, {T / 10:g}); at h = "
                f"n T the controller runs open loop (y interpolated between communication "
                f"points, u held) and the loop diverges (docs/fmu-hosting.md)")
        raise ScenarioError(
            f"{ctx}: step h={h:g} s does not divide the sample period T={T:g} s of '{inst}' "
            f"({models[inst].path.name}): a fixed step must reach every sample instant, h = T/n "
            f"(e.g. {T / 2:g}, {T / 5:g}, {T / 10:g})")
    return rows_per_sample


def bind(sc: Scenario, algorithm: str | None = None) -> Plan:
    """Resolve ``sc`` against its FMUs' model descriptions (see the module docstring)."""
    ctx = sc.source.name if sc.source is not None else sc.name
    algorithm = algorithm or sc.algorithm
    models = {f.name: read_model(f.path, f.name, need_binary=True) for f in sc.fmus}
    by_name = {inst: {v.name: v for v in m.md.modelVariables} for inst, m in models.items()}

    def ref(q: tuple[str, str], what: str) -> VarRef:
        inst, var = q
        v = by_name[inst].get(var)
        if v is None:
            raise ScenarioError(f"{ctx}: {what} '{inst}.{var}': {models[inst].path.name} has no "
                                f"variable '{var}'")
        return VarRef(inst, var, int(v.valueReference), v.type, v.causality or "local",
                      v.variability or "continuous")

    conns = []
    connected_inputs = set()
    for c in sc.connections:
        a = ref(c.src, "connection from")
        b = ref(c.dst, "connection to")
        if a.causality != "output":
            raise ScenarioError(f"{ctx}: connection from '{a.qualified}': its causality is "
                                f"{a.causality}, not output")
        if b.causality != "input":
            raise ScenarioError(f"{ctx}: connection to '{b.qualified}': its causality is "
                                f"{b.causality}, not input")
        if a.type != b.type:
            raise ScenarioError(f"{ctx}: connection {a.qualified} -> {b.qualified} joins "
                                f"{a.type} to {b.type}")
        if a.type == "String":
            raise ScenarioError(f"{ctx}: connection {a.qualified} -> {b.qualified}: String "
                                "connections are not supported")
        conns.append((a, b))
        connected_inputs.add((b.instance, b.name))

    start = []
    for q, value in sc.start:
        r = ref(q, "start value for")
        if r.causality not in ("parameter", "input") or r.variability == "constant":
            raise ScenarioError(f"{ctx}: start value for '{r.qualified}': a {r.variability} "
                                f"{r.causality} cannot be set")
        start.append((r, _coerce(f"{ctx}: start value", r, value)))

    events = []
    for ev in sc.events:
        r = ref(ev.target, "event sets")
        if r.causality == "input":
            if (r.instance, r.name) in connected_inputs:
                raise ScenarioError(f"{ctx}: event at t = {ev.time:g} sets '{r.qualified}', "
                                    "which is a connected input")
        elif not (r.causality == "parameter" and r.variability == "tunable"):
            raise ScenarioError(f"{ctx}: event at t = {ev.time:g} sets '{r.qualified}', a "
                                f"{r.variability} {r.causality}; only tunable parameters and "
                                "unconnected inputs can change during a run")
        if r.type == "String":
            raise ScenarioError(f"{ctx}: event sets String '{r.qualified}': not supported")
        value = ev.value
        if ev.relative:
            if r.type != "Real":
                raise ScenarioError(f"{ctx}: event at t = {ev.time:g} scales '{r.qualified}', "
                                    f"a {r.type}; only Real variables can be scaled")
            base = next((v for q, v in start if (q.instance, q.name) == ev.target), None)
            if base is None:
                mv = by_name[r.instance][r.name]
                base = float(mv.start) if mv.start is not None else None
            if base is None:
                raise ScenarioError(f"{ctx}: event at t = {ev.time:g} scales "
                                    f"'{r.qualified}', which has no start value")
            value = float(base) * float(ev.value)
        value = _coerce(f"{ctx}: event at t = {ev.time:g}", r, value)
        k = int(math.ceil((ev.time - sc.start_time) / sc.step - 1e-6))
        if k >= sc.n_steps:
            continue  # after the stop time: never applied
        events.append(ScheduledEvent(k, ev.time, sc.time_at(k), r, value))

    # record
    if sc.record.variables is None:
        qs = [(inst, v.name) for inst, m in models.items() for v in m.md.modelVariables
              if v.causality == "output"]
        qs += [(e.target.instance, e.target.name) for e in events
               if (e.target.instance, e.target.name) not in qs]
    else:
        qs = list(sc.record.variables)
    refs = []
    for q in qs:
        r = ref(q, "record")
        if r.type == "String":
            raise ScenarioError(f"{ctx}: record '{r.qualified}': String variables cannot be "
                                "recorded")
        refs.append(r)
    renames = {}
    for q, col in sc.record.columns:
        if sc.record.variables is None and q not in qs:
            raise ScenarioError(f"{ctx}: record.columns renames '{'.'.join(q)}', which is not "
                                "recorded")
        renames[q] = col
    # bare names for the variables not renamed, unless two of them (or a rename) share one
    bare_count: dict[str, int] = {}
    for r in refs:
        if (r.instance, r.name) not in renames:
            bare_count[r.name] = bare_count.get(r.name, 0) + 1
    taken = set(renames.values())
    record = []
    for r in refs:
        q = (r.instance, r.name)
        if q in renames:
            col = renames[q]
        elif bare_count[r.name] == 1 and r.name not in taken and r.name != "time":
            col = r.name
        else:
            col = r.qualified
        record.append((col, r))
    cols = [c for c, _ in record]
    dup = next((c for c in cols if cols.count(c) > 1), None)
    if dup is not None:
        raise ScenarioError(f"{ctx}: two recorded variables map to the column '{dup}'")
    if '"' in "".join(cols) or "," in "".join(cols):
        bad = next(c for c in cols if '"' in c or "," in c)
        raise ScenarioError(f"{ctx}: column name {bad!r} contains '\"' or ','; rename it in "
                            "record.columns")

    rows_per_sample = _check_sampled_controllers(ctx, sc, models, by_name, start, conns)

    # Gauss-Seidel order
    names = [f.name for f in sc.fmus]
    notes = []
    if sc.order is not None:
        order = list(sc.order)
    elif algorithm == "gauss-seidel":
        edges = [(a.instance, b.instance) if steps_before_consumers(models[a.instance].md, a.name)
                 else (b.instance, a.instance) for a, b in conns]
        try:
            order = gauss_seidel_order(names, edges)
        except ScenarioError as exc:
            raise ScenarioError(f"{ctx}: {exc}") from None
    else:
        order = names

    return Plan(scenario=sc, algorithm=algorithm, models=models, order=tuple(order),
                connections=tuple(conns), start=tuple(start), events=tuple(events),
                record=tuple(record), notes=tuple(notes), rows_per_sample=rows_per_sample)
