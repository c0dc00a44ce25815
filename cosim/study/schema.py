"""The study file: its schema and its validation into a frozen :class:`Study`.

A *study* (TOML, :func:`load_study`) names a base scenario (:mod:`cosim.scenarios`) and the
quantities varied between its runs; a varied quantity is the start value of one FMU variable
(``instance.variable``, set as ``nfbc run --set`` would set it) or a field of one of the scenario's
sensor faults (``faults[i].noise_std``, ``.seed``, ``.quantization``; :mod:`cosim.scenarios.faults`). The
base scenario's events still apply (a study of ``paper-payload`` still steps ``m_p`` at 15 s and
25 s).

Schema (every key optional unless marked)::

    description = "one line"
    scenario  = "paper-100s"     # (required) a name from cosim/scenarios/ or a path to a .toml
                                 # (relative to the study file)
    stop_time = 40.0             # [s] overrides the scenario's stop time
    step      = 0.001            # [s] overrides the scenario's communication step (a sampled
                                 # controller in the loop needs step = T/n of its period T)
    engine    = "fmpy"           # or "libcosim" (Jacobi)
    timeout   = 3600.0           # [s] wall-clock limit of one run
    metric    = "rms_e"          # the summary metric of study.json's worst case and the figures
    anchor    = "exact"          # also run every sample with this baseline controller of
                                 # cosim.scenarios.controllers (the exact-model anchor is told
                                 # the plant):
                                 # study.json then has its figures and the ratios to them

    [[faults]]                   # sensor faults added to the base scenario's (cosim.scenarios.faults;
    connection = "plant.y -> controller.y"   # fmpy engine), faults[0] the first of all
    noise_std = 1e-4

    [set]                        # fixed start values of every run
    "controller.c[4]" = 25.0

    [grid]                       # full factorial, last axis fastest
    "plant.m_p" = [0.5, 1.0, 2.0]                             # values
    "plant.k"   = { values = [0.5, 1.0, 2.0], relative = true }   # factors of the nominal value
    "controller.eta" = { linspace = [0.005, 0.02, 4] }        # start, stop, number of values

    [random]                     # Monte Carlo; with a grid: every grid point x every sample
    samples = 64                 # (required in [random])
    seed = 1                     # (required in [random])
    "plant.m_l"  = { rel = 0.3 }                  # uniform in nominal * [0.7, 1.3]
    "plant.c_l"  = { uniform = [0.005, 0.02] }    # also: normal = [mean, std],
                                                  #   loguniform = [lo, hi]; relative = true
                                                  #   makes them factors of the nominal value
    "controller.excitation_seed" = { seed = true }  # an integer in [0, 2^31 - 1]
    "controller.ref_order" = { integers = [2, 4] }  # inclusive; also: choice = [...]
    "faults[0].seed" = { seed = true }              # a fault's noise_std, seed or quantization

    [divergence]                 # a run beyond these bounds is "diverged"
    max_abs_e = 1.0              # [rad] max |y - y_d| over the metrics window
    max_abs_y = 6.283185307179586  # [rad] max |y| over the whole run (commissioning included)

The nominal value of a relative quantity is its start value in the base scenario, else the start
value in the FMU's model description (for a fault field: its value in the fault's table). Sample
``i`` of quantity ``q`` is drawn from a generator seeded by ``(seed, i, crc32(q))``: it depends on
nothing else, so adding samples or quantities leaves the existing draws as they are.
"""
from __future__ import annotations

import math
import re
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from ..scenarios.schema import ScenarioError, resolve_scenario
from ..scenarios.validation import check_finite, convert, type_name

__all__ = [
    "STUDY_DIR", "DEFAULT_TIMEOUT", "StudyError", "Axis", "Draw", "Divergence", "Study",
    "ENGINES", "ANCHORS", "fault_target", "resolve_study", "list_studies", "load_study",
    "parse_study"
]

STUDY_DIR = Path(__file__).resolve().parents[1] / "studies"   # cosim/studies/
DEFAULT_TIMEOUT = 3600.0
_SEED_MAX = 2**31 - 1


class StudyError(ScenarioError):
    """A study file (or its base scenario, or the output directory) is unusable; one line."""


# ---------------------------------------------------------------------------------------------
# Schema
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: ``name`` takes each of ``values`` (factors if ``relative``)."""

    name: str
    values: tuple[Any, ...]
    relative: bool = False


@dataclass(frozen=True)
class Draw:
    """One randomly sampled quantity: ``kind`` with ``params`` (see the module docstring)."""

    name: str
    kind: str  # uniform | normal | loguniform | integers | choice | seed
    params: tuple[Any, ...]
    relative: bool = False


@dataclass(frozen=True)
class Divergence:
    """Bounds beyond which a run counts as diverged [rad]."""

    max_abs_e: float = 1.0
    max_abs_y: float = 2.0 * math.pi


@dataclass(frozen=True)
class Study:
    """A validated study file (no FMU read yet)."""

    name: str
    source: Path | None
    description: str
    scenario: Path  # the base scenario file
    stop_time: float | None
    engine: str
    timeout: float
    metric: str
    fixed: tuple[tuple[str, Any], ...]
    grid: tuple[Axis, ...]
    samples: int | None  # None: no [random] table
    seed: int | None
    draws: tuple[Draw, ...]
    divergence: Divergence = field(default_factory=Divergence)
    faults: tuple[dict, ...] = ()  # [[faults]] tables added to the base scenario's
    step: float | None = None      # overrides the base scenario's communication step
    anchor: str | None = None  # a baseline of cosim.scenarios.controllers run on every sample

    @property
    def varied(self) -> tuple[str, ...]:
        """Names of the varied quantities, grid axes first, in file order."""
        return tuple(a.name for a in self.grid) + tuple(d.name for d in self.draws)

    @property
    def relative(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.grid if a.relative) + tuple(
            d.name for d in self.draws if d.relative)

    @property
    def n_runs(self) -> int:
        n = math.prod(len(a.values) for a in self.grid)
        n *= self.samples if self.samples is not None else 1
        return n * (2 if self.anchor else 1)


# ---------------------------------------------------------------------------------------------
# The file's tables as msgspec types (unknown keys refused; messages: cosim.scenarios.validation)
# ---------------------------------------------------------------------------------------------

Scalar = bool | int | float | str
Positive = Annotated[float, Meta(gt=0)]
Engine = Literal["fmpy", "libcosim"]
Anchor = Literal["exact", "pid"]
ENGINES = typing.get_args(Engine)
ANCHORS = typing.get_args(Anchor)   # baseline controllers of cosim.scenarios.controllers
_DRAW_KINDS = ("rel", "uniform", "normal", "loguniform", "integers", "choice", "seed")


class _StudyFile(Struct, forbid_unknown_fields=True, kw_only=True):
    hints: ClassVar[dict[str, str]] = {"scenario": "a scenario name or path",
                                       "metric": "the name of a summary metric"}
    description: str = ""
    scenario: Annotated[str, Meta(min_length=1)]   # a scenario name or a path to a .toml file
    stop_time: float | None = None
    step: Positive | None = None
    engine: Engine = "fmpy"
    timeout: Positive = DEFAULT_TIMEOUT
    metric: Annotated[str, Meta(min_length=1)] = "rms_e"   # the name of a summary metric
    anchor: Anchor | None = None
    faults: list[dict[str, Any]] = []         # validated with the base scenario's connections
    set: dict[str, Any] = {}
    grid: Annotated[dict[str, Any], Meta(min_length=1)] | None = None
    random: dict[str, Any] | None = None
    divergence: _Divergence | None = None


class _Divergence(Struct, forbid_unknown_fields=True, kw_only=True):
    max_abs_e: Positive = Divergence.max_abs_e
    max_abs_y: Positive = Divergence.max_abs_y


class _RandomHead(Struct, kw_only=True):      # [random]'s own keys; the others are quantities
    samples: Annotated[int, Meta(ge=1)]
    seed: Annotated[int, Meta(ge=0)]


class _AxisTable(Struct, forbid_unknown_fields=True, kw_only=True):
    hints: ClassVar[dict[str, str]] = {"linspace": "[start, stop, n]", "relative": "factors"}
    values: Annotated[list[Scalar], Meta(min_length=1)] | None = None
    linspace: tuple[float, float, Annotated[int, Meta(ge=1)]] | None = None   # start, stop, n
    relative: bool = False


class _DrawTable(Struct, forbid_unknown_fields=True, kw_only=True):
    hints: ClassVar[dict[str, str]] = {
        "rel": "a fraction: 0.3 is +-30 %", "uniform": "[lo, hi]", "normal": "[mean, std]",
        "loguniform": "[lo, hi]", "integers": "[lo, hi]", "seed": "seed = true"}
    rel: float | None = None
    uniform: tuple[float, float] | None = None
    normal: tuple[float, float] | None = None
    loguniform: tuple[float, float] | None = None
    integers: tuple[int, int] | None = None
    choice: Annotated[list[Scalar], Meta(min_length=1)] | None = None
    seed: bool | None = None
    relative: bool | None = None


_AXIS_KEYS = {f.encode_name for f in msgspec.structs.fields(_AxisTable)}
_DRAW_KEYS = {f.encode_name for f in msgspec.structs.fields(_DrawTable)}


def _convert(data: Any, type_: Any, ctx: str, key: str = "", where: str | None = None) -> Any:
    out = convert(data, type_, ctx, StudyError, key=key, where=where)
    check_finite(out, ctx, StudyError, key)
    return out


def _scalar(ctx: str, key: str, v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        raise StudyError(f"{ctx}: '{key}': values must be finite, got {v!r}")
    if not isinstance(v, (bool, int, float, str)):
        raise StudyError(f"{ctx}: '{key}': values must be numbers, booleans or strings, "
                         f"got {type_name(v)}")
    return v


_FAULT_NAME = re.compile(r"^faults\[(\d+)\]\.(noise_std|seed|quantization)$")


def fault_target(name: str) -> tuple[int, str] | None:
    """``faults[i].field`` -> ``(i, field)`` (0-based, as the scenario's messages count), else
    None."""
    m = _FAULT_NAME.match(name)
    return (int(m.group(1)), m.group(2)) if m else None


def _target(ctx: str, name: str) -> str:
    if name.startswith("faults["):
        if fault_target(name) is None:
            raise StudyError(f"{ctx}: '{name}': a fault quantity reads 'faults[i].noise_std', "
                             "'faults[i].seed' or 'faults[i].quantization'")
        return name
    inst, dot, var = name.partition(".")
    if not dot or not inst or not var:
        raise StudyError(f"{ctx}: '{name}' is not of the form 'instance.variable' (quote names "
                         "with dots or brackets: \"plant.m_p\" = ...)")
    return name


def _leaves(table: dict, spec_keys: set[str], prefix: str = "") -> list[tuple[str, Any]]:
    """Join TOML dotted keys back into names, stopping at spec tables (``{ values = ... }``)."""
    out = []
    for k, v in table.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and not (set(v) & spec_keys):
            out.extend(_leaves(v, spec_keys, name))
        else:
            out.append((name, v))
    return out


def _axis(ctx: str, name: str, spec: Any) -> Axis:
    where = f"[grid] '{name}'"
    if isinstance(spec, list):
        spec = {"values": spec}
    if not isinstance(spec, dict):
        raise StudyError(f"{ctx}: {where} must be an array of values or a table "
                         "{ values = [...] } / { linspace = [start, stop, n] }")
    a = _convert(spec, _AxisTable, ctx, key=name, where=where)
    if (a.values is None) == (a.linspace is None):
        raise StudyError(f"{ctx}: {where} needs exactly one of 'values' and 'linspace'")
    if a.values is not None:
        vals = list(a.values)
    else:
        vals = [float(x) for x in np.linspace(a.linspace[0], a.linspace[1], a.linspace[2])]
    if a.relative and not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                              for v in vals):
        raise StudyError(f"{ctx}: {where}: relative values must be numbers (factors)")
    seen = set()
    for v in vals:
        key = (type(v).__name__, v)
        if key in seen:
            raise StudyError(f"{ctx}: {where} lists {v!r} twice")
        seen.add(key)
    return Axis(name, tuple(vals), a.relative)


def _draw(ctx: str, name: str, spec: Any) -> Draw:
    where = f"[random] '{name}'"
    if not isinstance(spec, dict):
        raise StudyError(f"{ctx}: {where} must be a table, e.g. {{ rel = 0.3 }} or "
                         "{ uniform = [lo, hi] }")
    d = _convert(spec, _DrawTable, ctx, key=name, where=where)
    kinds = [k for k in _DRAW_KINDS if getattr(d, k) is not None]
    if len(kinds) != 1:
        raise StudyError(f"{ctx}: {where} needs exactly one of {', '.join(_DRAW_KINDS)}")
    kind = kinds[0]
    v = getattr(d, kind)
    relative = bool(d.relative)
    if kind == "rel":
        if not 0 <= v < 1:
            raise StudyError(f"{ctx}: {where}: 'rel' must be in [0, 1) (a fraction: 0.3 is "
                             f"+-30 %), got {v:g}")
        if d.relative is not None:
            raise StudyError(f"{ctx}: {where}: 'rel' is relative already; drop 'relative'")
        return Draw(name, "uniform", (1.0 - v, 1.0 + v), True)
    if kind == "seed":
        if v is not True or relative:
            raise StudyError(f"{ctx}: {where}: write seed = true (no 'relative')")
        return Draw(name, "seed", (0, _SEED_MAX))
    if kind == "choice":
        if relative:
            raise StudyError(f"{ctx}: {where}: 'choice' cannot be relative")
        return Draw(name, "choice", tuple(v))
    a, b = v
    if kind == "integers":
        if relative:
            raise StudyError(f"{ctx}: {where}: 'integers' takes two integers [lo, hi] "
                             "(no 'relative')")
        if b < a:
            raise StudyError(f"{ctx}: {where}: 'integers' needs lo <= hi, got {list(v)}")
        return Draw(name, "integers", (a, b))
    if kind == "normal" and b < 0:
        raise StudyError(f"{ctx}: {where}: the standard deviation must be >= 0, got {b:g}")
    if kind in ("uniform", "loguniform") and b < a:
        raise StudyError(f"{ctx}: {where}: '{kind}' needs lo <= hi, got [{a:g}, {b:g}]")
    if kind == "loguniform" and a <= 0:
        raise StudyError(f"{ctx}: {where}: 'loguniform' needs lo > 0, got {a:g}")
    return Draw(name, kind, (a, b), relative)



def resolve_study(source: str | Path) -> Path:
    """A study name from ``cosim/studies/`` (``payload-stiffness``) or a path to a TOML file."""
    s = str(source)
    p = Path(s)
    if s.endswith(".toml") or "/" in s or "\\" in s:
        if not p.is_file():
            raise StudyError(f"study file not found: {s}")
        return p
    candidate = STUDY_DIR / f"{s}.toml"
    if candidate.is_file():
        return candidate
    names = ", ".join(x.stem for x in sorted(STUDY_DIR.glob("*.toml"))) or "none"
    raise StudyError(f"unknown study '{s}' (known: {names}; or give a path to a .toml file)")


def list_studies() -> list[tuple[str, str]]:
    """``(name, description)`` of every study shipped in ``cosim/studies/``."""
    out = []
    for p in sorted(STUDY_DIR.glob("*.toml")):
        try:
            out.append((p.stem, load_study(p).description))
        except ScenarioError as exc:
            out.append((p.stem, f"(invalid: {exc})"))
    return out


def load_study(source: str | Path) -> Study:
    """Read and validate a study given by name or path (see the module docstring)."""
    path = resolve_study(source)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise StudyError(f"cannot read study file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{path.name}: invalid TOML: {exc}") from None
    return parse_study(data, name=path.stem, source=path)


def parse_study(data: dict, name: str = "study", source: Path | None = None) -> Study:
    """Validate a parsed study document; a relative scenario path is relative to ``source``."""
    ctx = source.name if source is not None else name
    f = _convert(data, _StudyFile, ctx)
    if "\n" in f.description:
        raise StudyError(f"{ctx}: 'description' must be a one-line string")
    scn = f.scenario
    looks_like_path = scn.endswith(".toml") or "/" in scn or "\\" in scn
    if looks_like_path and source is not None and not Path(scn).expanduser().is_absolute():
        scn = str(source.parent / scn)
    try:
        scenario = resolve_scenario(scn)
    except ScenarioError as exc:
        raise StudyError(f"{ctx}: {exc}") from None

    fixed = [(_target(ctx, qn), _scalar(ctx, qn, v)) for qn, v in _leaves(f.set, set())]
    grid = [_axis(ctx, _target(ctx, qn), spec)
            for qn, spec in _leaves(f.grid or {}, _AXIS_KEYS)]

    samples = seed = None
    draws = []
    if f.random is not None:
        head = _convert({k: v for k, v in f.random.items() if k in ("samples", "seed")},
                        _RandomHead, ctx, key="random")
        samples, seed = head.samples, head.seed
        body = {k: v for k, v in f.random.items() if k not in ("samples", "seed")}
        draws = [_draw(ctx, _target(ctx, qn), spec) for qn, spec in _leaves(body, _DRAW_KEYS)]

    if not grid and not draws:
        raise StudyError(f"{ctx}: nothing is varied: give a [grid] or a [random] table")
    names = [n for n, _ in fixed] + [a.name for a in grid] + [d.name for d in draws]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise StudyError(f"{ctx}: '{dup}' is given more than once in [set], [grid] and [random]")

    divergence = Divergence()
    if f.divergence is not None:
        divergence = Divergence(f.divergence.max_abs_e, f.divergence.max_abs_y)

    return Study(name=name, source=source, description=f.description, scenario=scenario,
                 stop_time=f.stop_time, engine=f.engine, timeout=f.timeout, metric=f.metric,
                 fixed=tuple(fixed), grid=tuple(grid), samples=samples, seed=seed,
                 draws=tuple(draws), divergence=divergence, faults=tuple(f.faults), step=f.step,
                 anchor=f.anchor)

