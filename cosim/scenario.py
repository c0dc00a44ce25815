"""Declarative co-simulation scenarios (TOML) and their binding to FMU model descriptions.

A scenario is read in two stages, each validated strictly with one-line errors
(:class:`ScenarioError`):

1. :func:`load_scenario` parses the TOML file into a frozen :class:`Scenario` (structure, keys,
   types, time grid) without touching any FMU;
2. :func:`bind` reads each FMU's ``modelDescription.xml`` and resolves every ``instance.variable``
   to a :class:`VarRef` (value reference, type, causality), checking that connections go from an
   output to an input of the same type, that start values and events target settable variables,
   and derives the Gauss-Seidel order. The result is a :class:`Plan`, which the engines execute.

Schema (every key optional unless marked)::

    description = "one line shown by `nfbc list`"
    start_time  = 0.0          # [s], may be negative (commissioning before t = 0)
    stop_time   = 40.0         # [s] (required)
    step        = 0.01         # [s] communication step h
    algorithm   = "gauss-seidel"   # or "jacobi"
    order       = ["controller", "plant"]   # Gauss-Seidel order; default: from the connections
                                            # (see _steps_before_consumers)

    [fmus.controller]          # instance name -> FMU (default: the project's two FMUs)
    path = "dist/NeuroFuzzyController.fmu"   # relative to the project root

    connections = [ { from = "plant.y", to = "controller.y" }, ... ]

    [start.plant]              # start values, set before initialisation
    m_p = 1.0
    [start.controller]
    "c[1]" = 20.0              # names with brackets or dots must be quoted

    [[events]]                 # timed parameter changes
    time = 15.0
    set = { "plant.m_p" = 4.0 }
    [[events]]                 # ... or relative to the variable's start value (the scenario's
    time = 25.0                #     [start] value, else the model's): here 2 x the start payload
    scale = { "plant.m_p" = 2.0 }

    [record]
    variables = ["plant.y", "controller.y_d", ...]   # CSV column order
    columns = { "controller.u" = "u" }              # optional renames

    [metrics]
    y = "y"; y_d = "y_d"; u = "u"   # CSV columns of the tracking metrics
    threshold = 0.05                # [rad] recovery bound
    from_time = 0.0                 # default: max(start_time, 0)

Column names default to the bare variable name when it is unique among the recorded variables, and
to ``instance.variable`` otherwise.
"""
from __future__ import annotations

import hashlib
import math
import tomllib
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

__all__ = [
    "ScenarioError",
    "PROJECT_ROOT",
    "SCENARIO_DIR",
    "DEFAULT_FMUS",
    "DEFAULT_CONNECTIONS",
    "Scenario",
    "FmuSpec",
    "Connection",
    "Event",
    "RecordSpec",
    "MetricsSpec",
    "VarRef",
    "ModelInfo",
    "Plan",
    "ScheduledEvent",
    "list_scenarios",
    "resolve_scenario",
    "load_scenario",
    "parse_scenario",
    "parse_set",
    "with_overrides",
    "read_model",
    "bind",
    "gauss_seidel_order",
]

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"

DEFAULT_FMUS = {
    "controller": "dist/NeuroFuzzyController.fmu",
    "plant": "dist/FlexibleJointPlant.fmu",
}
DEFAULT_CONNECTIONS = (("plant.y", "controller.y"), ("controller.u", "plant.u"))
ALGORITHMS = ("gauss-seidel", "jacobi")

_TIME_EPS = 1e-9


class ScenarioError(ValueError):
    """A scenario (or an override, or an FMU it names) is invalid; the message is one line."""


# ---------------------------------------------------------------------------------------------
# Stage 1: the scenario file
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FmuSpec:
    """One FMU instance: its name in the scenario and the path of the .fmu file."""

    name: str
    path: Path


@dataclass(frozen=True)
class Connection:
    """``src`` (``instance.output``) feeds ``dst`` (``instance.input``)."""

    src: tuple[str, str]
    dst: tuple[str, str]


@dataclass(frozen=True)
class Event:
    """At ``time`` set ``instance.variable`` to ``value`` (``relative``: to ``value`` times its
    start value)."""

    time: float
    target: tuple[str, str]
    value: Any
    relative: bool = False


@dataclass(frozen=True)
class RecordSpec:
    """Recorded variables in column order; ``None`` means every output of every FMU."""

    variables: tuple[tuple[str, str], ...] | None = None
    columns: tuple[tuple[tuple[str, str], str], ...] = ()


@dataclass(frozen=True)
class MetricsSpec:
    """Which CSV columns the summary metrics use, the recovery bound and the window start."""

    y: str = "y"
    y_d: str = "y_d"
    u: str = "u"
    threshold: float = 0.05
    from_time: float | None = None


@dataclass(frozen=True)
class Scenario:
    """A validated scenario file (no FMU read yet)."""

    name: str
    source: Path | None
    description: str
    start_time: float
    stop_time: float
    step: float
    algorithm: str
    order: tuple[str, ...] | None
    fmus: tuple[FmuSpec, ...]
    connections: tuple[Connection, ...]
    start: tuple[tuple[tuple[str, str], Any], ...]
    events: tuple[Event, ...]
    record: RecordSpec
    metrics: MetricsSpec
    faults: tuple = ()                   # cosim.engine.faults.SensorFault, applied by the FMPy engine

    @property
    def n_steps(self) -> int:
        """Number of communication steps from ``start_time`` to ``stop_time``."""
        return int(round((self.stop_time - self.start_time) / self.step))

    def time_at(self, k: int) -> float:
        """The k-th communication point ``t0 + k h`` (never a running sum of h)."""
        return self.start_time + k * self.step

    @property
    def metrics_from(self) -> float:
        if self.metrics.from_time is not None:
            return self.metrics.from_time
        return max(self.start_time, 0.0)


_TOP_KEYS = {
    "description", "start_time", "stop_time", "step", "algorithm", "order", "fmus",
    "connections", "start", "events", "record", "metrics", "faults",
}


def _where(ctx: str, key: str | None = None) -> str:
    return f"{ctx}: " if key is None else f"{ctx}: '{key}'"


def _type_name(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            dict: "table"}.get(type(v), type(v).__name__)


def _number(ctx: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{ctx}: '{key}' must be a number, got {_type_name(v)} {v!r}")
    x = float(v)
    if not math.isfinite(x):
        raise ScenarioError(f"{ctx}: '{key}' must be finite, got {v!r}")
    return x


def _string(ctx: str, key: str, v: Any) -> str:
    if not isinstance(v, str):
        raise ScenarioError(f"{ctx}: '{key}' must be a string, got {_type_name(v)} {v!r}")
    return v


def _table(ctx: str, key: str, v: Any) -> dict:
    if not isinstance(v, dict):
        raise ScenarioError(f"{ctx}: '{key}' must be a table, got {_type_name(v)}")
    return v


def _no_unknown(ctx: str, where: str, table: dict, allowed: set[str]) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ScenarioError(
            f"{ctx}: unknown key '{unknown[0]}' in {where} (allowed: {', '.join(sorted(allowed))})"
        )


def _qualified(ctx: str, what: str, s: Any) -> tuple[str, str]:
    """Split ``instance.variable`` at the first dot."""
    if not isinstance(s, str):
        raise ScenarioError(f"{ctx}: {what} must be a string 'instance.variable', got {s!r}")
    inst, dot, var = s.partition(".")
    if not dot or not inst or not var:
        raise ScenarioError(f"{ctx}: {what} '{s}' is not of the form 'instance.variable'")
    return inst, var


def _flatten(table: dict, prefix: str = "") -> list[tuple[str, Any]]:
    """Join TOML dotted keys back into names: {plant: {m_p: 4}} -> [("plant.m_p", 4)]."""
    out = []
    for k, v in table.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.extend(_flatten(v, name))
        else:
            out.append((name, v))
    return out


def _scalar_value(ctx: str, name: str, v: Any) -> Any:
    if isinstance(v, (bool, int, str)):
        return v
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ScenarioError(f"{ctx}: value of '{name}' must be finite, got {v!r}")
        return v
    raise ScenarioError(f"{ctx}: value of '{name}' must be a number, boolean or string, "
                        f"got {_type_name(v)}")


def resolve_scenario(source: str | Path) -> Path:
    """A scenario name from ``cosim/scenarios/`` (``paper-payload``) or a path to a TOML file."""
    s = str(source)
    p = Path(s)
    candidate = SCENARIO_DIR / f"{s}.toml"           # shipped names may have folders: faults/noise
    if not s.endswith(".toml") and candidate.is_file():
        return candidate
    if s.endswith(".toml") or "/" in s or "\\" in s:
        if not p.is_file():
            raise ScenarioError(f"scenario file not found: {s}")
        return p
    names = ", ".join(_name(x) for x in sorted(SCENARIO_DIR.rglob("*.toml"))) or "none"
    raise ScenarioError(f"unknown scenario '{s}' (known: {names}; or give a path to a .toml file)")


def list_scenarios() -> list[tuple[str, str]]:
    """``(name, description)`` of every scenario shipped in ``cosim/scenarios/``."""
    out = []
    for p in sorted(SCENARIO_DIR.rglob("*.toml")):
        try:
            sc = load_scenario(p)
            out.append((_name(p), sc.description))
        except ScenarioError as exc:
            out.append((_name(p), f"(invalid: {exc})"))
    return out


def _name(path: Path) -> str:
    """Name of a shipped scenario: its path below cosim/scenarios/ without .toml."""
    return path.relative_to(SCENARIO_DIR).with_suffix("").as_posix()


def load_scenario(source: str | Path, root: Path | None = None) -> Scenario:
    """Read and validate a scenario given by name or path (see the module docstring)."""
    path = resolve_scenario(source)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path.name}: invalid TOML: {exc}") from None
    return parse_scenario(data, name=path.stem, source=path, root=root)


def parse_scenario(data: dict, name: str = "scenario", source: Path | None = None,
                   root: Path | None = None) -> Scenario:
    """Validate a parsed TOML document; relative FMU paths are resolved against ``root``."""
    ctx = source.name if source is not None else name
    root = PROJECT_ROOT if root is None else Path(root)
    _no_unknown(ctx, "the top level", data, _TOP_KEYS)

    description = _string(ctx, "description", data.get("description", ""))
    if "\n" in description:
        raise ScenarioError(f"{ctx}: 'description' must be one line")
    if "stop_time" not in data:
        raise ScenarioError(f"{ctx}: missing required key 'stop_time'")
    start_time = _number(ctx, "start_time", data.get("start_time", 0.0))
    stop_time = _number(ctx, "stop_time", data["stop_time"])
    step = _number(ctx, "step", data.get("step", 0.01))
    _check_grid(ctx, start_time, stop_time, step)

    algorithm = _string(ctx, "algorithm", data.get("algorithm", "gauss-seidel"))
    if algorithm not in ALGORITHMS:
        raise ScenarioError(f"{ctx}: 'algorithm' must be one of {', '.join(ALGORITHMS)}, "
                            f"got {algorithm!r}")

    # FMUs
    if "fmus" in data:
        fmus_t = _table(ctx, "fmus", data["fmus"])
        if not fmus_t:
            raise ScenarioError(f"{ctx}: 'fmus' is empty")
        fmus = []
        for inst, spec in fmus_t.items():
            if not inst.isidentifier():
                raise ScenarioError(f"{ctx}: instance name '{inst}' must be an identifier")
            spec = _table(ctx, f"fmus.{inst}", spec)
            _no_unknown(ctx, f"[fmus.{inst}]", spec, {"path"})
            if "path" not in spec:
                raise ScenarioError(f"{ctx}: missing 'path' in [fmus.{inst}]")
            p = Path(_string(ctx, f"fmus.{inst}.path", spec["path"])).expanduser()
            fmus.append(FmuSpec(inst, p if p.is_absolute() else root / p))
        default_conns = False
    else:
        fmus = [FmuSpec(k, root / v) for k, v in DEFAULT_FMUS.items()]
        default_conns = True
    names = [f.name for f in fmus]

    def check_inst(inst: str, what: str) -> None:
        if inst not in names:
            raise ScenarioError(f"{ctx}: {what} names unknown instance '{inst}' "
                                f"(instances: {', '.join(names)})")

    # order
    order = None
    if "order" in data:
        o = data["order"]
        if not isinstance(o, list) or not all(isinstance(x, str) for x in o):
            raise ScenarioError(f"{ctx}: 'order' must be an array of instance names")
        for x in o:
            check_inst(x, "'order'")
        if sorted(o) != sorted(names):
            raise ScenarioError(f"{ctx}: 'order' must list every instance exactly once "
                                f"({', '.join(names)})")
        order = tuple(o)

    # connections
    conns = []
    if "connections" in data:
        cl = data["connections"]
        if not isinstance(cl, list):
            raise ScenarioError(f"{ctx}: 'connections' must be an array of tables "
                                "{ from = 'a.y', to = 'b.u' }")
        for i, c in enumerate(cl):
            w = f"connections[{i}]"
            if not isinstance(c, dict):
                raise ScenarioError(f"{ctx}: {w} must be a table {{ from = ..., to = ... }}")
            _no_unknown(ctx, w, c, {"from", "to"})
            if "from" not in c or "to" not in c:
                raise ScenarioError(f"{ctx}: {w} needs both 'from' and 'to'")
            src = _qualified(ctx, f"{w}.from", c["from"])
            dst = _qualified(ctx, f"{w}.to", c["to"])
            check_inst(src[0], f"{w}.from")
            check_inst(dst[0], f"{w}.to")
            conns.append(Connection(src, dst))
    elif default_conns:
        conns = [Connection(tuple(a.split(".", 1)), tuple(b.split(".", 1)))
                 for a, b in DEFAULT_CONNECTIONS]
    seen_dst = {}
    for c in conns:
        if c.dst in seen_dst:
            raise ScenarioError(f"{ctx}: input '{'.'.join(c.dst)}' is fed by two connections")
        seen_dst[c.dst] = c

    # start values
    start = []
    if "start" in data:
        st = _table(ctx, "start", data["start"])
        for inst, vals in st.items():
            check_inst(inst, f"[start.{inst}]")
            vals = _table(ctx, f"start.{inst}", vals)
            for var, v in _flatten(vals):
                start.append(((inst, var), _scalar_value(ctx, f"{inst}.{var}", v)))

    # events
    events = []
    if "events" in data:
        el = data["events"]
        if not isinstance(el, list):
            raise ScenarioError(f"{ctx}: 'events' must be an array of tables ([[events]])")
        for i, ev in enumerate(el):
            w = f"events[{i}]"
            if not isinstance(ev, dict):
                raise ScenarioError(f"{ctx}: {w} must be a table with 'time' and 'set'")
            _no_unknown(ctx, w, ev, {"time", "set", "scale"})
            if "time" not in ev or ("set" in ev) == ("scale" in ev):
                raise ScenarioError(f"{ctx}: {w} needs 'time' and one of 'set' (values) and "
                                    "'scale' (factors of the start values)")
            t = _number(ctx, f"{w}.time", ev["time"])
            if t <= start_time + _TIME_EPS:
                raise ScenarioError(f"{ctx}: {w}.time = {t:g} is not after start_time = "
                                    f"{start_time:g} (use [start] for initial values)")
            key = "set" if "set" in ev else "scale"
            sets = _table(ctx, f"{w}.{key}", ev[key])
            if not sets:
                raise ScenarioError(f"{ctx}: {w}.{key} is empty")
            for qname, v in _flatten(sets):
                target = _qualified(ctx, f"{w}.{key} key", qname)
                check_inst(target[0], f"{w}.{key}")
                value = _scalar_value(ctx, qname, v)
                if key == "scale" and (isinstance(value, (bool, str))):
                    raise ScenarioError(f"{ctx}: {w}.scale '{qname}' must be a number (a "
                                        f"factor of the start value), got {value!r}")
                events.append(Event(t, target, value, relative=key == "scale"))
    events.sort(key=lambda e: e.time)  # stable: same-time events keep file order

    # sensor faults on connections
    faults = _parse_faults(ctx, data.get("faults", []), conns)

    # record
    record = RecordSpec()
    if "record" in data:
        rt = _table(ctx, "record", data["record"])
        _no_unknown(ctx, "[record]", rt, {"variables", "columns"})
        variables = None
        if "variables" in rt:
            vl = rt["variables"]
            if not isinstance(vl, list) or not vl:
                raise ScenarioError(f"{ctx}: record.variables must be a non-empty array of "
                                    "'instance.variable' strings")
            variables = []
            for x in vl:
                q = _qualified(ctx, "record.variables entry", x)
                check_inst(q[0], f"record.variables entry '{x}'")
                if q in variables:
                    raise ScenarioError(f"{ctx}: record.variables lists '{x}' twice")
                variables.append(q)
            variables = tuple(variables)
        renames = []
        if "columns" in rt:
            ct = _table(ctx, "record.columns", rt["columns"])
            for qname, col in ct.items():
                q = _qualified(ctx, "record.columns key", qname)
                if variables is not None and q not in variables:
                    raise ScenarioError(f"{ctx}: record.columns renames '{qname}', which is not "
                                        "in record.variables")
                col = _string(ctx, f"record.columns.{qname}", col)
                if not col or col == "time" or '"' in col or "," in col:
                    raise ScenarioError(f"{ctx}: column name {col!r} for '{qname}' is not "
                                        "allowed (empty, 'time', or containing '\"' or ',')")
                renames.append((q, col))
        record = RecordSpec(variables, tuple(renames))

    # metrics
    metrics = MetricsSpec()
    if "metrics" in data:
        mt = _table(ctx, "metrics", data["metrics"])
        _no_unknown(ctx, "[metrics]", mt, {"y", "y_d", "u", "threshold", "from_time"})
        kw = {}
        for k in ("y", "y_d", "u"):
            if k in mt:
                kw[k] = _string(ctx, f"metrics.{k}", mt[k])
        if "threshold" in mt:
            kw["threshold"] = _number(ctx, "metrics.threshold", mt["threshold"])
            if kw["threshold"] <= 0:
                raise ScenarioError(f"{ctx}: metrics.threshold must be > 0")
        if "from_time" in mt:
            kw["from_time"] = _number(ctx, "metrics.from_time", mt["from_time"])
        metrics = MetricsSpec(**kw)

    return Scenario(
        name=name, source=source, description=description, start_time=start_time,
        stop_time=stop_time, step=step, algorithm=algorithm, order=order, fmus=tuple(fmus),
        connections=tuple(conns), start=tuple(start), events=tuple(events), record=record,
        metrics=metrics, faults=faults,
    )


def _parse_faults(ctx: str, fl: Any, conns: list) -> tuple:
    """``[[faults]]`` tables (cosim.engine.faults): each on one of the scenario's connections."""
    from .engine.faults import FAULT_KEYS, SensorFault

    if not isinstance(fl, list):
        raise ScenarioError(f"{ctx}: 'faults' must be an array of tables ([[faults]])")
    out = []
    known = {(c.src, c.dst) for c in conns}
    for i, ft in enumerate(fl):
        w = f"faults[{i}]"
        ft = _table(ctx, w, ft)
        _no_unknown(ctx, w, ft, FAULT_KEYS)
        spec = _string(ctx, f"{w}.connection", ft.get("connection", ""))
        parts = [p.strip() for p in spec.split("->")]
        if len(parts) != 2:
            raise ScenarioError(f"{ctx}: {w}.connection = {spec!r} must read 'a.out -> b.in'")
        src, dst = (_qualified(ctx, f"{w}.connection", p) for p in parts)
        if (src, dst) not in known:
            raise ScenarioError(f"{ctx}: {w}.connection {spec!r} is not one of the scenario's "
                                "connections")
        noise = _number(ctx, f"{w}.noise_std", ft.get("noise_std", 0.0))
        q = ft.get("quantization", 0)
        if isinstance(q, bool) or not isinstance(q, int) or q < 0:
            raise ScenarioError(f"{ctx}: {w}.quantization = {q!r} must be an integer >= 0 "
                                "(counts per revolution; 0: none)")
        seed = ft.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ScenarioError(f"{ctx}: {w}.seed = {seed!r} must be an integer >= 0")
        if noise < 0:
            raise ScenarioError(f"{ctx}: {w}.noise_std = {noise!r} must be >= 0")
        drops = []
        for j, d in enumerate(ft.get("dropouts", [])):
            if (not isinstance(d, list) or len(d) != 2 or isinstance(d[1], bool)
                    or not isinstance(d[1], int) or d[1] < 1):
                raise ScenarioError(f"{ctx}: {w}.dropouts[{j}] = {d!r} must be [start_time, "
                                    "samples >= 1]")
            drops.append((_number(ctx, f"{w}.dropouts[{j}]", d[0]), d[1]))
        freeze = ft.get("freeze")
        if freeze is not None:
            if not isinstance(freeze, list) or len(freeze) != 2:
                raise ScenarioError(f"{ctx}: {w}.freeze = {freeze!r} must be [start_time, duration]")
            freeze = (_number(ctx, f"{w}.freeze", freeze[0]), _number(ctx, f"{w}.freeze", freeze[1]))
            if freeze[1] <= 0:
                raise ScenarioError(f"{ctx}: {w}.freeze duration {freeze[1]!r} must be > 0")
        out.append(SensorFault(src, dst, noise, seed, q, tuple(drops), freeze))
    return tuple(out)


def _check_grid(ctx: str, start_time: float, stop_time: float, step: float) -> None:
    if step <= 0:
        raise ScenarioError(f"{ctx}: 'step' must be > 0, got {step:g}")
    if stop_time <= start_time:
        raise ScenarioError(f"{ctx}: stop_time = {stop_time:g} must be after start_time = "
                            f"{start_time:g}")
    n = (stop_time - start_time) / step
    if not math.isfinite(n):
        raise ScenarioError(f"{ctx}: stop_time - start_time = {stop_time - start_time:g} s is too "
                            f"many steps of {step:g} s to count")
    if abs(n - round(n)) > 1e-6:
        raise ScenarioError(f"{ctx}: stop_time - start_time = {stop_time - start_time:g} s is not "
                            f"a whole number of steps of {step:g} s")


def parse_set(text: str) -> tuple[tuple[str, str], Any]:
    """Parse a ``--set instance.variable=value`` option (value: number, true/false or string)."""
    lhs, eq, rhs = text.partition("=")
    lhs, rhs = lhs.strip(), rhs.strip()
    if not eq or not rhs:
        raise ScenarioError(f"--set {text!r}: expected instance.variable=value")
    target = _qualified("--set", "the target", lhs)
    if rhs.lower() in ("true", "false"):
        value: Any = rhs.lower() == "true"
    else:
        try:
            value = int(rhs)
        except ValueError:
            try:
                value = float(rhs)
            except ValueError:
                value = rhs
        if isinstance(value, float) and not math.isfinite(value):
            raise ScenarioError(f"--set {text!r}: value must be finite")
    return target, value


def with_overrides(sc: Scenario, sets: list[tuple[tuple[str, str], Any]] = (),
                   stop_time: float | None = None, algorithm: str | None = None,
                   step: float | None = None) -> Scenario:
    """A copy of ``sc`` with extra start values (later ones win), another stop time, algorithm or
    communication step."""
    names = [f.name for f in sc.fmus]
    start = dict(sc.start)
    for target, value in sets:
        if target[0] not in names:
            raise ScenarioError(f"--set {'.'.join(target)}: unknown instance '{target[0]}' "
                                f"(instances: {', '.join(names)})")
        start[target] = value
    changes: dict[str, Any] = {"start": tuple(start.items())}
    if step is not None:
        if not (math.isfinite(step) and step > 0):
            raise ScenarioError(f"--step must be finite and > 0, got {step!r}")
        changes["step"] = float(step)
    if stop_time is not None:
        if not math.isfinite(stop_time):
            raise ScenarioError(f"--stop-time must be finite, got {stop_time!r}")
        changes["stop_time"] = float(stop_time)
    if step is not None or stop_time is not None:
        what = "--stop-time" if step is None else "--step"
        _check_grid(what, sc.start_time, changes.get("stop_time", sc.stop_time),
                    changes.get("step", sc.step))
    if algorithm is not None:
        if algorithm not in ALGORITHMS:
            raise ScenarioError(f"unknown algorithm {algorithm!r}")
        changes["algorithm"] = algorithm
    return replace(sc, **changes)


# ---------------------------------------------------------------------------------------------
# Stage 2: binding to the model descriptions
# ---------------------------------------------------------------------------------------------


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
class ModelInfo:
    """An FMU file with its parsed model description and checksum."""

    path: Path
    md: Any  # fmpy.model_description.ModelDescription
    sha256: str

    @property
    def model_identifier(self) -> str:
        return self.md.coSimulation.modelIdentifier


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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_model(path: Path, label: str = "", need_binary: bool = False) -> ModelInfo:
    """Read an FMU's model description; one-line :class:`ScenarioError` for any broken file.

    Refused: a missing path, a directory, a file that is not a zip or has no modelDescription.xml,
    an entry that could be extracted outside the FMU's folder (absolute, '..', backslash,
    symbolic link), corrupt zip data (every entry's CRC is checked), an unreadable model
    description, FMI other than 2.0, no co-simulation; with ``need_binary`` (co-simulation) also
    no binary for this platform.
    """
    import fmpy

    who = f"{label}: " if label else ""
    path = Path(path)
    if not path.exists():
        hint = " (run `nfbc build`)" if path.parent.name == "dist" else ""
        raise ScenarioError(f"{who}FMU not found: {path}{hint}")
    if not path.is_file():
        raise ScenarioError(f"{who}not a file: {path}")
    if not zipfile.is_zipfile(path):
        raise ScenarioError(f"{who}{path} is not an FMU (not a zip file)")
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
            if "modelDescription.xml" not in names:
                raise ScenarioError(f"{who}{path} is not an FMU (no modelDescription.xml)")
            _check_members(zf, path, who)
            version = _fmi_version(zf)
        if version != "2.0":  # FMPy cannot always parse other versions' descriptions
            raise ScenarioError(f"{who}{path} is an FMI {version} FMU; only FMI 2.0 is supported")
        md = fmpy.read_model_description(str(path), validate=False)
    except ScenarioError:
        raise
    except Exception as exc:  # broken XML, bad zip members, ...
        msg = " ".join(str(exc).split())
        raise ScenarioError(f"{who}{path} has an unreadable model description: {msg}") from None
    if md.fmiVersion != "2.0":
        raise ScenarioError(f"{who}{path} is an FMI {md.fmiVersion} FMU; only FMI 2.0 is supported")
    if md.coSimulation is None:
        raise ScenarioError(f"{who}{path} does not support co-simulation")
    if need_binary:
        binary = (f"binaries/{fmpy.platform}/{md.coSimulation.modelIdentifier}"
                  f"{fmpy.sharedLibraryExtension}")
        if binary not in names:
            raise ScenarioError(f"{who}{path} has no binary for this platform ({binary})")
    return ModelInfo(path, md, _sha256(path))


def _unsafe_member(info: zipfile.ZipInfo) -> str | None:
    """Why extracting this zip entry could write outside the FMU's folder (None: it cannot)."""
    name = info.filename
    if name.startswith(("/", "\\")) or (len(name) > 1 and name[1] == ":"):
        return "an absolute path"
    if "\\" in name:
        return "a backslash (FMI 2.0 wants forward slashes)"
    if ".." in name.split("/"):
        return "a '..' component"
    if (info.external_attr >> 16) & 0o170000 == 0o120000:
        return "a symbolic link"
    return None


def _check_members(zf: zipfile.ZipFile, path: Path, who: str) -> None:
    """Refuse an FMU whose entries could be extracted outside its folder (zip slip), or whose
    data is corrupt, before anything unpacks it.

    FMPy's extract refuses absolute names and backslashes, and Python's zipfile drops '..'
    components, but libcosim unpacks by itself: with libcosimpy 0.0.6 an entry '../../x' was
    written two levels above its unpack folder, and an absolute entry crashed the process
    (docs/reliability.md).
    """
    for info in zf.infolist():
        why = _unsafe_member(info)
        if why is not None:
            raise ScenarioError(f"{who}{path} is refused: its entry {info.filename!r} has {why} "
                                "and could be extracted outside the FMU's folder")
    try:
        bad = zf.testzip()
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, NotImplementedError,
            zlib.error) as exc:
        msg = " ".join(str(exc).split())
        raise ScenarioError(f"{who}{path} is corrupt: {msg}") from None
    if bad is not None:
        raise ScenarioError(f"{who}{path} is corrupt: entry {bad!r} fails its CRC check")


def _fmi_version(zf: zipfile.ZipFile) -> str | None:
    """The fmiVersion attribute of modelDescription.xml's root element (XML errors propagate)."""
    from xml.etree.ElementTree import iterparse

    with zf.open("modelDescription.xml") as f:
        for _event, element in iterparse(f, events=("start",)):
            return element.get("fmiVersion")
    return None


_PY_TYPES = {"Real": "number", "Integer": "integer", "Enumeration": "integer",
             "Boolean": "boolean", "String": "string"}


def _coerce(ctx: str, ref: VarRef, value: Any) -> Any:
    t = ref.type
    ok = (
        (t == "Real" and isinstance(value, (int, float)) and not isinstance(value, bool))
        or (t in ("Integer", "Enumeration") and isinstance(value, int)
            and not isinstance(value, bool))
        or (t == "Boolean" and isinstance(value, bool))
        or (t == "String" and isinstance(value, str))
    )
    if not ok:
        raise ScenarioError(f"{ctx}: {ref.qualified} is {t}, so its value must be "
                            f"{'a' if t != 'Integer' else 'an'} {_PY_TYPES.get(t, t)}, "
                            f"got {value!r}")
    return float(value) if t == "Real" else value


def _steps_before_consumers(md: Any, var_name: str) -> bool:
    """Gauss-Seidel: must the FMU owning this output step before the FMUs it feeds?

    Yes if the output is ``discrete`` (a sampled value, computed by doStep at ``t_k`` and held
    over ``[t_k, t_(k+1))``, as a sampled-data controller's ``u``) or may depend directly on the
    FMU's inputs (no ModelStructure dependencies attribute means "depends on everything"). No if it
    is a continuous output declared free of input dependencies, or the FMU has no inputs at all
    (a plant's ``y``, a signal source): its consumers then read its value at ``t_k``, before it
    advances.
    """
    var = next((v for v in md.modelVariables if v.name == var_name), None)
    if var is not None and var.variability == "discrete":
        return True
    if not any(v.causality == "input" for v in md.modelVariables):
        return False
    for u in md.outputs:
        if u.variable is not None and u.variable.name == var_name:
            if u.dependencies is None:
                return True
            return any(d.causality == "input" for d in u.dependencies)
    return True


def gauss_seidel_order(names: list[str], edges: list[tuple[str, str]]) -> list[str]:
    """Topological order of ``names`` under ``edges`` (a before b); ties keep declaration order.

    Raises :class:`ScenarioError` naming the instances of a cycle if there is one.
    """
    succ = {n: set() for n in names}
    indeg = {n: 0 for n in names}
    for a, b in edges:
        if a != b and b not in succ[a]:
            succ[a].add(b)
            indeg[b] += 1
    order = []
    ready = [n for n in names if indeg[n] == 0]
    while ready:
        n = ready.pop(0)
        order.append(n)
        for m in names:  # declaration order
            if m in succ[n]:
                indeg[m] -= 1
                if indeg[m] == 0:
                    ready.append(m)
        ready.sort(key=names.index)
    if len(order) != len(names):
        loop = [n for n in names if n not in order]
        raise ScenarioError(
            "cannot derive a Gauss-Seidel order: in the loop through "
            f"{', '.join(loop)} no FMU is marked as stepping first (a discrete, sampled output) "
            "or last (a continuous output without input dependencies); state order = [...] "
            "in the scenario"
        )
    return order


def _check_sampled_controllers(ctx, sc, models, by_name, start, conns) -> int:
    """Refuse a communication step a sampled controller in a loop cannot be stepped with; return
    the communication steps per sample period (``T / h``, 1 without such a controller).

    A sampled controller (an FMU with a fixed parameter ``T`` [s] and an output
    ``tracking_start``: the project's controllers, fmu_src/fmi/sampling.py) takes samples at the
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
        edges = [(a.instance, b.instance) if _steps_before_consumers(models[a.instance].md, a.name)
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
