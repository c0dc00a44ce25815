"""The scenario file: its schema, its validation into a frozen :class:`Scenario`, overrides.

A scenario is read in two stages, each validated strictly with one-line errors
(:class:`ScenarioError`):

1. :func:`load_scenario` parses the TOML file into a frozen :class:`Scenario` (structure, keys,
   types, time grid) without touching any FMU;
2. :func:`cosim.scenarios.binding.bind` reads each FMU's ``modelDescription.xml`` and resolves
   every ``instance.variable`` to a ``VarRef`` (value reference, type, causality), checking that
   connections go from an output to an input of the same type, that start values and events
   target settable variables, and derives the Gauss-Seidel order. The result is a ``Plan``, which
   the engines execute.

Schema (every key optional unless marked)::

    description = "one line shown by `nfbc list`"
    start_time  = 0.0          # [s], may be negative (commissioning before t = 0)
    stop_time   = 40.0         # [s] (required)
    step        = 0.01         # [s] communication step h
    algorithm   = "gauss-seidel"   # or "jacobi"
    order       = ["controller", "plant"]   # Gauss-Seidel order; default: from the connections
                                            # (see cosim.scenarios.ordering)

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

import math
import tomllib
import typing
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from msgspec import Meta, Struct

from .validation import check_finite, convert, type_name

__all__ = [
    "ScenarioError",
    "PROJECT_ROOT",
    "SCENARIO_DIR",
    "DEFAULT_FMUS",
    "DEFAULT_CONNECTIONS",
    "ALGORITHMS",
    "Scenario",
    "FmuSpec",
    "Connection",
    "Event",
    "RecordSpec",
    "MetricsSpec",
    "list_scenarios",
    "resolve_scenario",
    "load_scenario",
    "parse_scenario",
    "parse_set",
    "with_overrides",
]

PROJECT_ROOT = Path(__file__).resolve().parents[2]
SCENARIO_DIR = Path(__file__).resolve().parent   # the shipped scenario files sit beside this module

DEFAULT_FMUS = {
    "controller": "dist/NeuroFuzzyController.fmu",
    "plant": "dist/FlexibleJointPlant.fmu",
}
DEFAULT_CONNECTIONS = (("plant.y", "controller.y"), ("controller.u", "plant.u"))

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
    faults: tuple = ()                   # cosim.scenarios.faults.SensorFault, applied by the engine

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


# ---------------------------------------------------------------------------------------------
# The file's tables as msgspec types (unknown keys refused; messages: cosim.scenarios.validation)
# ---------------------------------------------------------------------------------------------

Positive = Annotated[float, Meta(gt=0)]
Algorithm = Literal["gauss-seidel", "jacobi"]
ALGORITHMS = typing.get_args(Algorithm)
Count = Annotated[int, Meta(ge=0)]


class _Fmu(Struct, forbid_unknown_fields=True):
    path: str


class _Connection(Struct, forbid_unknown_fields=True, rename={"src": "from", "dst": "to"}):
    needs: ClassVar[str] = "needs both 'from' and 'to'"
    src: str
    dst: str


class _Event(Struct, forbid_unknown_fields=True, kw_only=True):
    needs: ClassVar[str] = ("needs 'time' and one of 'set' (values) and 'scale' (factors of the "
                            "start values)")
    time: float
    set: dict[str, Any] | None = None
    scale: dict[str, Any] | None = None


class _Fault(Struct, forbid_unknown_fields=True, kw_only=True):
    hints: ClassVar[dict[str, str]] = {
        "connection": "'a.out -> b.in'", "quantization": "counts per revolution; 0: none",
        "dropouts": "[[start_time, samples], ...]", "freeze": "[start_time, duration]"}
    connection: str = ""
    noise_std: Annotated[float, Meta(ge=0)] = 0.0
    seed: Count = 0
    quantization: Count = 0          # counts per revolution; 0: none
    dropouts: list[tuple[float, Annotated[int, Meta(ge=1)]]] = []   # [start_time, samples]
    freeze: tuple[float, Positive] | None = None                     # [start_time, duration]


class _Record(Struct, forbid_unknown_fields=True, kw_only=True):
    variables: Annotated[list[str], Meta(min_length=1)] | None = None
    columns: dict[str, Any] = {}               # instance.variable -> column name


class _Metrics(Struct, forbid_unknown_fields=True, kw_only=True):
    y: str = "y"
    y_d: str = "y_d"
    u: str = "u"
    threshold: float = 0.05
    from_time: float | None = None


class _ScenarioFile(Struct, forbid_unknown_fields=True, kw_only=True):
    hints: ClassVar[dict[str, str]] = {"order": "instance names"}
    description: str = ""
    start_time: float = 0.0
    stop_time: float
    step: Positive = 0.01
    algorithm: Algorithm = "gauss-seidel"
    order: list[str] | None = None
    fmus: dict[str, Any] | None = None         # instance -> _Fmu, each checked under its name
    connections: list[_Connection] | None = None
    start: dict[str, Any] = {}                 # instance -> table of start values
    events: list[_Event] = []
    record: _Record | None = None
    metrics: _Metrics | None = None
    faults: list[_Fault] = []




def _convert(data: Any, type_: Any, ctx: str, key: str = "", where: str | None = None) -> Any:
    out = convert(data, type_, ctx, ScenarioError, key=key, where=where)
    check_finite(out, ctx, ScenarioError, key)
    return out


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
                        f"got {type_name(v)}")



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
    f = _convert(data, _ScenarioFile, ctx)

    if "\n" in f.description:
        raise ScenarioError(f"{ctx}: 'description' must be one line")
    _check_grid(ctx, f.start_time, f.stop_time, f.step)

    # FMUs
    if f.fmus is not None:
        if not f.fmus:
            raise ScenarioError(f"{ctx}: 'fmus' is empty")
        fmus = []
        for inst, spec in f.fmus.items():
            if not inst.isidentifier():
                raise ScenarioError(f"{ctx}: instance name '{inst}' must be an identifier")
            spec = _convert(spec, _Fmu, ctx, key=f"fmus.{inst}")
            p = Path(spec.path).expanduser()
            fmus.append(FmuSpec(inst, p if p.is_absolute() else root / p))
    else:
        fmus = [FmuSpec(k, root / v) for k, v in DEFAULT_FMUS.items()]
    names = [x.name for x in fmus]

    def check_inst(inst: str, what: str) -> None:
        if inst not in names:
            raise ScenarioError(f"{ctx}: {what} names unknown instance '{inst}' "
                                f"(instances: {', '.join(names)})")

    # order
    order = None
    if f.order is not None:
        for x in f.order:
            check_inst(x, "'order'")
        if sorted(f.order) != sorted(names):
            raise ScenarioError(f"{ctx}: 'order' must list every instance exactly once "
                                f"({', '.join(names)})")
        order = tuple(f.order)

    # connections
    conns = []
    if f.connections is not None:
        for i, c in enumerate(f.connections):
            w = f"connections[{i}]"
            src = _qualified(ctx, f"{w}.from", c.src)
            dst = _qualified(ctx, f"{w}.to", c.dst)
            check_inst(src[0], f"{w}.from")
            check_inst(dst[0], f"{w}.to")
            conns.append(Connection(src, dst))
    elif f.fmus is None:
        conns = [Connection(tuple(a.split(".", 1)), tuple(b.split(".", 1)))
                 for a, b in DEFAULT_CONNECTIONS]
    seen_dst = {}
    for c in conns:
        if c.dst in seen_dst:
            raise ScenarioError(f"{ctx}: input '{'.'.join(c.dst)}' is fed by two connections")
        seen_dst[c.dst] = c

    # start values
    start = []
    for inst, vals in f.start.items():
        check_inst(inst, f"[start.{inst}]")
        for var, v in _flatten(_convert(vals, dict, ctx, key=f"start.{inst}")):
            start.append(((inst, var), _scalar_value(ctx, f"{inst}.{var}", v)))

    # events
    events = []
    for i, ev in enumerate(f.events):
        w = f"events[{i}]"
        if (ev.set is None) == (ev.scale is None):
            raise ScenarioError(f"{ctx}: {w} {_Event.needs}")
        if ev.time <= f.start_time + _TIME_EPS:
            raise ScenarioError(f"{ctx}: {w}.time = {ev.time:g} is not after start_time = "
                                f"{f.start_time:g} (use [start] for initial values)")
        key = "set" if ev.set is not None else "scale"
        sets = ev.set if ev.set is not None else ev.scale
        if not sets:
            raise ScenarioError(f"{ctx}: {w}.{key} is empty")
        for qname, v in _flatten(sets):
            target = _qualified(ctx, f"{w}.{key} key", qname)
            check_inst(target[0], f"{w}.{key}")
            value = _scalar_value(ctx, qname, v)
            if key == "scale" and (isinstance(value, (bool, str))):
                raise ScenarioError(f"{ctx}: {w}.scale '{qname}' must be a number (a "
                                    f"factor of the start value), got {value!r}")
            events.append(Event(ev.time, target, value, relative=key == "scale"))
    events.sort(key=lambda e: e.time)  # stable: same-time events keep file order

    # sensor faults on connections
    faults = _faults(ctx, f.faults, conns)

    # record
    record = RecordSpec()
    if f.record is not None:
        variables = None
        if f.record.variables is not None:
            variables = []
            for x in f.record.variables:
                q = _qualified(ctx, "record.variables entry", x)
                check_inst(q[0], f"record.variables entry '{x}'")
                if q in variables:
                    raise ScenarioError(f"{ctx}: record.variables lists '{x}' twice")
                variables.append(q)
            variables = tuple(variables)
        renames = []
        for qname, col in f.record.columns.items():
            q = _qualified(ctx, "record.columns key", qname)
            if variables is not None and q not in variables:
                raise ScenarioError(f"{ctx}: record.columns renames '{qname}', which is not "
                                    "in record.variables")
            if not isinstance(col, str):
                raise ScenarioError(f"{ctx}: 'record.columns.{qname}' must be a string, got "
                                    f"{type_name(col)} {col!r}")
            if not col or col == "time" or '"' in col or "," in col:
                raise ScenarioError(f"{ctx}: column name {col!r} for '{qname}' is not "
                                    "allowed (empty, 'time', or containing '\"' or ',')")
            renames.append((q, col))
        record = RecordSpec(variables, tuple(renames))

    # metrics
    metrics = MetricsSpec()
    if f.metrics is not None:
        mt = f.metrics
        if mt.threshold <= 0:
            raise ScenarioError(f"{ctx}: metrics.threshold must be > 0")
        metrics = MetricsSpec(y=mt.y, y_d=mt.y_d, u=mt.u, threshold=mt.threshold,
                              from_time=mt.from_time)

    return Scenario(
        name=name, source=source, description=f.description, start_time=f.start_time,
        stop_time=f.stop_time, step=f.step, algorithm=f.algorithm, order=order,
        fmus=tuple(fmus), connections=tuple(conns), start=tuple(start), events=tuple(events),
        record=record, metrics=metrics, faults=faults,
    )


def _faults(ctx: str, tables: list[_Fault], conns: list) -> tuple:
    """``[[faults]]`` tables (cosim.scenarios.faults): each on one of the scenario's connections."""
    from .faults import SensorFault

    out = []
    known = {(c.src, c.dst) for c in conns}
    for i, ft in enumerate(tables):
        w = f"faults[{i}]"
        spec = ft.connection
        parts = [p.strip() for p in spec.split("->")]
        if len(parts) != 2:
            raise ScenarioError(f"{ctx}: {w}.connection = {spec!r} must read 'a.out -> b.in'")
        src, dst = (_qualified(ctx, f"{w}.connection", p) for p in parts)
        if (src, dst) not in known:
            raise ScenarioError(f"{ctx}: {w}.connection {spec!r} is not one of the scenario's "
                                "connections")
        out.append(SensorFault(src, dst, ft.noise_std, ft.seed, ft.quantization,
                               tuple(ft.dropouts), ft.freeze))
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
