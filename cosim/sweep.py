"""Parameter studies: many co-simulations of one scenario, run on ``dask.distributed``.

A *study* (TOML, :func:`load_study`) names a base scenario (:mod:`cosim.scenario`) and the
quantities varied between its runs; a varied quantity is the start value of one FMU variable
(``instance.variable``, set as ``nfbc run --set`` would set it) or a field of one of the scenario's
sensor faults (``faults[i].noise_std``, ``.seed``, ``.quantization``; :mod:`cosim.engine.faults`). The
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
                                 # cosim.compare (the exact-model anchor is told the plant):
                                 # study.json then has its figures and the ratios to them

    [[faults]]                   # sensor faults added to the base scenario's (cosim.engine.faults;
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

Run status (one per run, in ``runs.csv``):

``ok``
    completed within the bounds;
``diverged``
    ``|y|`` or ``|y - y_d|`` beyond the ``[divergence]`` bounds, or ``y`` not finite (whether or not
    an FMU failed afterwards; the FMU's message is kept);
``error``
    an FMU failed (fmi2Discard/Error/Fatal) or the run could not be set up;
``timeout``
    not finished within ``timeout`` (stopped between two steps; a run stuck inside one FMU call
    is cancelled by the client and its worker restarted);
``crashed``
    the worker process died during the run (the scheduler gave up on the task).

Layout of this module: the study schema and the pure functions (expansion, run ids,
classification, aggregation, tables, figures) first; then :func:`execute_run`, which runs one
co-simulation in the calling process; then the Dask plumbing (:func:`run_study`). The output
directory::

    DIR/manifest.json        what the study is (its fingerprint guards --resume)
    DIR/runs.jsonl           one JSON record per finished run, appended as runs finish (journal)
    DIR/runs.csv             one row per run: varied values, status, message, every metric
    DIR/study.json           the aggregate: success rate, percentiles, worst case, failures
    DIR/runs/<run_id>/summary.json   each run's full summary (as ``nfbc run`` writes it)
    DIR/heatmap_<metric>.png (2-D grid) | DIR/line_<metric>.png (1-D grid)
    DIR/distribution_<metric>.png (Monte Carlo: histogram and empirical CDF)
"""
from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import tempfile
import threading
import time as _time
import tomllib
import warnings
import zlib
from collections import Counter
import dataclasses
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from .scenario import (FmuSpec, Scenario, ScenarioError, load_scenario, resolve_scenario,
                       with_overrides)

__all__ = [
    "StudyError",
    "STUDY_DIR",
    "STATUSES",
    "Axis",
    "Draw",
    "Divergence",
    "Study",
    "RunSpec",
    "RunTask",
    "load_study",
    "parse_study",
    "resolve_study",
    "list_studies",
    "nominal_values",
    "expand",
    "run_id",
    "draw_value",
    "classify",
    "flatten_metrics",
    "aggregate",
    "table",
    "write_table",
    "read_journal",
    "make_figures",
    "execute_run",
    "fault_target",
    "base_scenario",
    "prepare",
    "run_study",
]

STUDY_DIR = Path(__file__).resolve().parent / "studies"
STATUSES = ("ok", "diverged", "error", "timeout", "crashed")
ENGINES = ("fmpy", "libcosim")
DEFAULT_TIMEOUT = 3600.0
SUMMARISED = ("rms_e", "max_abs_e", "max_abs_u", "chatter_rms_du", "max_abs_y")
PERCENTILES = (5, 25, 50, 75, 95)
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
    anchor: str | None = None  # a baseline controller of cosim.compare run on every sample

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


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: the varied values (actual values, relative ones already scaled)."""

    run_id: str
    index: int
    grid_index: tuple[int, ...]
    sample: int | None
    values: tuple[tuple[str, Any], ...]
    controller: str = "nfbc"  # "nfbc" (the scenario's own) or the study's anchor

    @property
    def value_map(self) -> dict[str, Any]:
        return dict(self.values)


_TOP = {"description", "scenario", "stop_time", "step", "engine", "timeout", "metric", "faults", "set",
        "grid",
        "random", "divergence", "anchor"}
ANCHORS = ("exact", "pid")
_DRAW_KINDS = ("rel", "uniform", "normal", "loguniform", "integers", "choice", "seed")


def _tname(v: Any) -> str:
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            dict: "table"}.get(type(v), type(v).__name__)


def _num(ctx: str, key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise StudyError(f"{ctx}: '{key}' must be a finite number, got {_tname(v)} {v!r}")
    return float(v)


def _scalar(ctx: str, key: str, v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        raise StudyError(f"{ctx}: '{key}': values must be finite, got {v!r}")
    if not isinstance(v, (bool, int, float, str)):
        raise StudyError(f"{ctx}: '{key}': values must be numbers, booleans or strings, "
                         f"got {_tname(v)}")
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


def _unknown(ctx: str, where: str, table: dict, allowed: Iterable[str]) -> None:
    bad = sorted(set(table) - set(allowed))
    if bad:
        raise StudyError(f"{ctx}: unknown key '{bad[0]}' in {where} "
                         f"(allowed: {', '.join(sorted(allowed))})")


def _axis(ctx: str, name: str, spec: Any) -> Axis:
    where = f"[grid] '{name}'"
    if isinstance(spec, list):
        spec = {"values": spec}
    if not isinstance(spec, dict):
        raise StudyError(f"{ctx}: {where} must be an array of values or a table "
                         "{ values = [...] } / { linspace = [start, stop, n] }")
    _unknown(ctx, where, spec, {"values", "linspace", "relative"})
    relative = spec.get("relative", False)
    if not isinstance(relative, bool):
        raise StudyError(f"{ctx}: {where}: 'relative' must be true or false")
    if ("values" in spec) == ("linspace" in spec):
        raise StudyError(f"{ctx}: {where} needs exactly one of 'values' and 'linspace'")
    if "values" in spec:
        vals = spec["values"]
        if not isinstance(vals, list) or not vals:
            raise StudyError(f"{ctx}: {where}: 'values' must be a non-empty array")
        vals = [_scalar(ctx, name, v) for v in vals]
    else:
        ls = spec["linspace"]
        if (not isinstance(ls, list) or len(ls) != 3 or isinstance(ls[2], bool)
                or not isinstance(ls[2], int) or ls[2] < 1):
            raise StudyError(f"{ctx}: {where}: 'linspace' must be [start, stop, n] with an "
                             "integer n >= 1")
        a, b = _num(ctx, f"{name}.linspace", ls[0]), _num(ctx, f"{name}.linspace", ls[1])
        vals = [float(x) for x in np.linspace(a, b, ls[2])]
    if relative and not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                            for v in vals):
        raise StudyError(f"{ctx}: {where}: relative values must be numbers (factors)")
    seen = set()
    for v in vals:
        key = (type(v).__name__, v)
        if key in seen:
            raise StudyError(f"{ctx}: {where} lists {v!r} twice")
        seen.add(key)
    return Axis(name, tuple(vals), relative)


def _draw(ctx: str, name: str, spec: Any) -> Draw:
    where = f"[random] '{name}'"
    if not isinstance(spec, dict):
        raise StudyError(f"{ctx}: {where} must be a table, e.g. {{ rel = 0.3 }} or "
                         "{ uniform = [lo, hi] }")
    _unknown(ctx, where, spec, set(_DRAW_KINDS) | {"relative"})
    kinds = [k for k in _DRAW_KINDS if k in spec]
    if len(kinds) != 1:
        raise StudyError(f"{ctx}: {where} needs exactly one of {', '.join(_DRAW_KINDS)}")
    kind = kinds[0]
    v = spec[kind]
    relative = spec.get("relative", False)
    if not isinstance(relative, bool):
        raise StudyError(f"{ctx}: {where}: 'relative' must be true or false")
    if kind == "rel":
        x = _num(ctx, f"{name}.rel", v)
        if not 0 <= x < 1:
            raise StudyError(f"{ctx}: {where}: 'rel' must be in [0, 1) (a fraction: 0.3 is "
                             f"+-30 %), got {x:g}")
        if "relative" in spec:
            raise StudyError(f"{ctx}: {where}: 'rel' is relative already; drop 'relative'")
        return Draw(name, "uniform", (1.0 - x, 1.0 + x), True)
    if kind == "seed":
        if v is not True or relative:
            raise StudyError(f"{ctx}: {where}: write seed = true (no 'relative')")
        return Draw(name, "seed", (0, _SEED_MAX))
    if kind == "choice":
        if not isinstance(v, list) or not v:
            raise StudyError(f"{ctx}: {where}: 'choice' must be a non-empty array")
        if relative:
            raise StudyError(f"{ctx}: {where}: 'choice' cannot be relative")
        return Draw(name, "choice", tuple(_scalar(ctx, name, x) for x in v))
    if not isinstance(v, list) or len(v) != 2:
        raise StudyError(f"{ctx}: {where}: '{kind}' must be an array of two numbers")
    if kind == "integers":
        if relative or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            raise StudyError(f"{ctx}: {where}: 'integers' takes two integers [lo, hi] "
                             "(no 'relative')")
        if v[1] < v[0]:
            raise StudyError(f"{ctx}: {where}: 'integers' needs lo <= hi, got {v}")
        return Draw(name, "integers", (int(v[0]), int(v[1])))
    a, b = _num(ctx, f"{name}.{kind}", v[0]), _num(ctx, f"{name}.{kind}", v[1])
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
    _unknown(ctx, "the top level", data, _TOP)
    description = data.get("description", "")
    if not isinstance(description, str) or "\n" in description:
        raise StudyError(f"{ctx}: 'description' must be a one-line string")
    if "scenario" not in data:
        raise StudyError(f"{ctx}: missing required key 'scenario' (a scenario name or path)")
    scn = data["scenario"]
    if not isinstance(scn, str) or not scn:
        raise StudyError(f"{ctx}: 'scenario' must be a scenario name or a path to a .toml file")
    looks_like_path = scn.endswith(".toml") or "/" in scn or "\\" in scn
    if looks_like_path and source is not None and not Path(scn).expanduser().is_absolute():
        scn = str(source.parent / scn)
    try:
        scenario = resolve_scenario(scn)
    except ScenarioError as exc:
        raise StudyError(f"{ctx}: {exc}") from None

    stop_time = None
    if "stop_time" in data:
        stop_time = _num(ctx, "stop_time", data["stop_time"])
    step = None
    if "step" in data:
        step = _num(ctx, "step", data["step"])
        if step <= 0:
            raise StudyError(f"{ctx}: 'step' must be > 0, got {step!r}")
    engine = data.get("engine", "fmpy")
    if engine not in ENGINES:
        raise StudyError(f"{ctx}: 'engine' must be one of {', '.join(ENGINES)}, got {engine!r}")
    timeout = _num(ctx, "timeout", data.get("timeout", DEFAULT_TIMEOUT))
    if timeout <= 0:
        raise StudyError(f"{ctx}: 'timeout' must be > 0 s, got {timeout:g}")
    metric = data.get("metric", "rms_e")
    if not isinstance(metric, str) or not metric:
        raise StudyError(f"{ctx}: 'metric' must be the name of a summary metric (e.g. rms_e)")

    fixed = []
    if "set" in data:
        if not isinstance(data["set"], dict):
            raise StudyError(f"{ctx}: 'set' must be a table of start values")
        for qn, v in _leaves(data["set"], set()):
            fixed.append((_target(ctx, qn), _scalar(ctx, qn, v)))

    grid = []
    if "grid" in data:
        if not isinstance(data["grid"], dict) or not data["grid"]:
            raise StudyError(f"{ctx}: 'grid' must be a non-empty table of axes")
        for qn, spec in _leaves(data["grid"], {"values", "linspace", "relative"}):
            grid.append(_axis(ctx, _target(ctx, qn), spec))

    samples = seed = None
    draws = []
    if "random" in data:
        rt = data["random"]
        if not isinstance(rt, dict):
            raise StudyError(f"{ctx}: 'random' must be a table")
        for key in ("samples", "seed"):
            if key not in rt:
                raise StudyError(f"{ctx}: [random] needs '{key}'")
            v = rt[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "samples" else 0):
                raise StudyError(f"{ctx}: [random] '{key}' must be an integer "
                                 f">= {1 if key == 'samples' else 0}, got {v!r}")
        samples, seed = int(rt["samples"]), int(rt["seed"])
        body = {k: v for k, v in rt.items() if k not in ("samples", "seed")}
        for qn, spec in _leaves(body, set(_DRAW_KINDS) | {"relative"}):
            draws.append(_draw(ctx, _target(ctx, qn), spec))

    if not grid and not draws:
        raise StudyError(f"{ctx}: nothing is varied: give a [grid] or a [random] table")
    names = [n for n, _ in fixed] + [a.name for a in grid] + [d.name for d in draws]
    dup = next((n for n in names if names.count(n) > 1), None)
    if dup is not None:
        raise StudyError(f"{ctx}: '{dup}' is given more than once in [set], [grid] and [random]")

    divergence = Divergence()
    if "divergence" in data:
        dt = data["divergence"]
        if not isinstance(dt, dict):
            raise StudyError(f"{ctx}: 'divergence' must be a table")
        _unknown(ctx, "[divergence]", dt, {"max_abs_e", "max_abs_y"})
        kw = {k: _num(ctx, f"divergence.{k}", v) for k, v in dt.items()}
        for k, v in kw.items():
            if v <= 0:
                raise StudyError(f"{ctx}: divergence.{k} must be > 0, got {v:g}")
        divergence = Divergence(**kw)

    anchor = data.get("anchor")
    if anchor is not None and anchor not in ANCHORS:
        raise StudyError(f"{ctx}: 'anchor' must be one of {', '.join(ANCHORS)} (a baseline "
                         f"controller of cosim.compare), got {anchor!r}")
    faults = data.get("faults", [])
    if not isinstance(faults, list) or not all(isinstance(f, dict) for f in faults):
        raise StudyError(f"{ctx}: 'faults' must be an array of tables ([[faults]], as in a "
                         "scenario)")

    return Study(name=name, source=source, description=description, scenario=scenario,
                 stop_time=stop_time, engine=engine, timeout=timeout, metric=metric,
                 fixed=tuple(fixed), grid=tuple(grid), samples=samples, seed=seed,
                 draws=tuple(draws), divergence=divergence, faults=tuple(faults), step=step,
                 anchor=anchor)


# ---------------------------------------------------------------------------------------------
# Pure functions: expansion, ids, classification, aggregation
# ---------------------------------------------------------------------------------------------


def _canonical(x: Any) -> str:
    return json.dumps(x, sort_keys=True, separators=(",", ":"), allow_nan=False)


def run_id(values: Sequence[tuple[str, Any]], sample: int | None) -> str:
    """Stable id of a run: a digest of its varied values (repr-exact) and its sample index."""
    body = _canonical({"values": sorted([n, v] for n, v in values), "sample": sample})
    return hashlib.sha256(body.encode()).hexdigest()[:12]


def draw_value(draw: Draw, seed: int, sample: int, nominal: float | None = None) -> Any:
    """Sample ``sample`` of ``draw``: a function of ``(seed, sample, draw.name)`` only."""
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(sample, zlib.crc32(draw.name.encode())))
    rng = np.random.default_rng(ss)
    a, *rest = draw.params + (None,)
    b = rest[0]
    if draw.kind == "uniform":
        x = float(rng.uniform(a, b))
    elif draw.kind == "normal":
        x = float(rng.normal(a, b))
    elif draw.kind == "loguniform":
        x = float(math.exp(rng.uniform(math.log(a), math.log(b))))
    elif draw.kind in ("integers", "seed"):
        return int(rng.integers(a, b, endpoint=True))
    elif draw.kind == "choice":
        return draw.params[int(rng.integers(len(draw.params)))]
    else:  # pragma: no cover - parse_study admits no other kind
        raise ValueError(draw.kind)
    if draw.relative:
        if nominal is None:
            raise StudyError(f"'{draw.name}' is relative but has no nominal value")
        x *= nominal
    return x


def expand(study: Study, nominal: Mapping[str, float]) -> list[RunSpec]:
    """Every run of ``study`` in order (grid points, last axis fastest, then samples).

    ``nominal`` maps each relative quantity to its nominal value (:func:`nominal_values`).
    """
    for n in study.relative:
        if n not in nominal:
            raise StudyError(f"'{n}' is relative but has no nominal value")
    axes = [[(a.name, v * nominal[a.name] if a.relative else v) for v in a.values]
            for a in study.grid]
    samples = range(study.samples) if study.samples is not None else [None]
    runs = []
    for gidx in itertools.product(*(range(len(a.values)) for a in study.grid)):
        point = [axes[i][j] for i, j in enumerate(gidx)]
        for s in samples:
            drawn = [(d.name, draw_value(d, study.seed, s, nominal.get(d.name)))
                     for d in study.draws] if s is not None else []
            values = tuple(point + drawn)
            runs.append(RunSpec(run_id(values, s), len(runs), tuple(gidx), s, values))
    if study.anchor:  # the same samples again with the anchor controller
        for r in list(runs):
            rid = run_id(r.values + (("controller", study.anchor),), r.sample)
            runs.append(replace(r, run_id=rid, index=len(runs), controller=study.anchor))
    ids = Counter(r.run_id for r in runs)
    dup = next((i for i, c in ids.items() if c > 1), None)
    if dup is not None:  # pragma: no cover - distinct grid values and sample indices
        raise StudyError(f"two runs of the study have the same id {dup}")
    return runs


def classify(master_status: str, master_message: str | None, timed_out: bool,
             metrics: Mapping[str, Any], y_stats: Mapping[str, Any] | None,
             bounds: Divergence) -> tuple[str, str | None]:
    """The run's status and message from what the master reported and the trajectory.

    ``y_stats``: ``{"max_abs_y": float | None, "finite": bool}`` over the whole run (None when
    ``y`` was not recorded). Divergence takes precedence: an FMU that fails because its inputs
    blew up reports the consequence, not the cause.
    """
    reasons = []
    if y_stats is not None:
        if not y_stats.get("finite", True):
            reasons.append("y is not finite")
        m = y_stats.get("max_abs_y")
        if m is not None and math.isfinite(m) and m > bounds.max_abs_y:
            reasons.append(f"max |y| = {m:.4g} rad > {bounds.max_abs_y:.4g}")
    me = metrics.get("max_abs_e")
    if isinstance(me, float) and math.isfinite(me) and me > bounds.max_abs_e:
        reasons.append(f"max |y - y_d| = {me:.4g} rad > {bounds.max_abs_e:.4g}")
    if reasons:
        tail = f"; then {master_message}" if master_status != "ok" and master_message else ""
        return "diverged", "; ".join(reasons) + tail
    if timed_out:
        return "timeout", master_message
    if master_status == "ok":
        return "ok", None
    return "error", master_message


def flatten_metrics(m: Mapping[str, Any]) -> dict[str, Any]:
    """Summary metrics as flat columns: ``recovery`` becomes ``recovery_<t_event>s``."""
    out = {}
    for k, v in m.items():
        if k == "recovery":
            for r in v or ():
                out[f"recovery_{r['event_time']:g}s"] = r["recovery_s"]
        elif isinstance(v, (dict, list)):
            continue
        else:
            out[k] = v
    return out


def _plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars to Python, non-finite floats to None, paths to str."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _stats(xs: Sequence[float]) -> dict[str, Any]:
    a = np.asarray([x for x in xs if _finite(x)], dtype=float)
    if a.size == 0:
        return {"n": 0}
    out: dict[str, Any] = {"n": int(a.size), "mean": float(a.mean()), "min": float(a.min())}
    for p in PERCENTILES:
        out[f"p{p}"] = float(np.percentile(a, p))
    out["max"] = float(a.max())
    return out


def _recovery_names(recs: Iterable[Mapping]) -> list[str]:
    names = {k for rec in recs for k in rec.get("metrics", {}) if k.startswith("recovery_")}
    return sorted(names, key=lambda k: float(k[len("recovery_"):-1]))


def _counted(done: Sequence[Mapping]) -> dict[str, Any]:
    """Status counts, success rate and percentiles of the metrics over ``done`` (ok runs); a
    recovery that never settled counts as unsettled (and is left out of its percentiles)."""
    counts = {s: 0 for s in STATUSES}
    for rec in done:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    ok = [rec for rec in done if rec["status"] == "ok"]
    names = list(SUMMARISED) + _recovery_names(done)
    out = {"finished": len(done), "status_counts": counts,
           "success_rate": (len(ok) / len(done)) if done else None,
           "metrics": {m: _stats([rec["metrics"].get(m) for rec in ok]) for m in names}}
    for m in _recovery_names(done):
        out["metrics"][m]["unsettled"] = sum(1 for rec in ok if rec["metrics"].get(m) is None)
    return out


def aggregate(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping]) -> dict:
    """The content of ``study.json`` (pure): counts, success rate, percentiles, worst case; with an
    anchor, the anchor's figures (same samples) and the ratios of the percentiles to them."""
    anchor_runs = [r for r in runs if r.controller != "nfbc"]
    runs = [r for r in runs if r.controller == "nfbc"]
    done = [records[r.run_id] for r in runs if r.run_id in records]
    counts = {s: 0 for s in STATUSES}
    for rec in done:
        counts[rec["status"]] = counts.get(rec["status"], 0) + 1
    ok = [rec for rec in done if rec["status"] == "ok"]
    metric = study.metric
    worst = None
    cands = [rec for rec in ok if _finite(rec["metrics"].get(metric))]
    if cands:
        w = max(cands, key=lambda rec: rec["metrics"][metric])
        worst = {"run_id": w["run_id"], "index": w["index"], "values": w["values"],
                 metric: w["metrics"][metric],
                 **{k: w["metrics"].get(k) for k in SUMMARISED if k != metric}}
    names = [metric] + [m for m in SUMMARISED if m != metric] + _recovery_names(done)
    out = {
        "study": study.name,
        "description": study.description,
        "study_file": str(study.source) if study.source else None,
        "scenario": str(study.scenario),
        "stop_time": study.stop_time,
        "step": study.step,
        "engine": study.engine,
        "varied": [{"name": a.name, "kind": "grid", "relative": a.relative,
                    "values": list(a.values)} for a in study.grid]
                  + [{"name": d.name, "kind": d.kind, "relative": d.relative,
                      "params": list(d.params)} for d in study.draws],
        "samples": study.samples,
        "seed": study.seed,
        "runs": len(runs),
        "finished": len(done),
        "complete": len(done) == len(runs) and all(r.run_id in records for r in anchor_runs),
        "status_counts": counts,
        "success_rate": (len(ok) / len(done)) if done else None,
        "metric": metric,
        "percentiles_over": "runs with status ok",
        "metrics": {m: _stats([rec["metrics"].get(m) for rec in ok]) for m in names},
        "worst_case": worst,
        "anchor": None,
        "failures": [{"run_id": rec["run_id"], "index": rec["index"], "values": rec["values"],
                      "status": rec["status"], "message": rec["message"]}
                     for rec in sorted(done, key=lambda r: r["index"])
                     if rec["status"] != "ok"][:200],
    }
    for m in _recovery_names(done):
        out["metrics"][m]["unsettled"] = sum(1 for rec in ok if rec["metrics"].get(m) is None)
    if study.anchor:
        adone = [records[r.run_id] for r in anchor_runs if r.run_id in records]
        anc = {"controller": study.anchor, "runs": len(anchor_runs), **_counted(adone)}
        ratios = {}
        for m, st in out["metrics"].items():
            a_st = anc["metrics"].get(m, {})
            ratios[m] = {p: (st[p] / a_st[p] if _finite(st.get(p)) and _finite(a_st.get(p))
                             and a_st[p] > 0 else None) for p in ("p50", "p95")}
        anc["ratio"] = ratios   # this controller's percentile over the anchor's
        out["anchor"] = anc
    return out


_FIXED_COLS = ("run_id", "index", "sample")
_STATUS_COLS = ("status", "message", "failed_instance", "steps_completed", "steps",
                "wall_time_s", "cpu_time_s", "worker")


def table(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping],
          nominal: Mapping[str, float]) -> tuple[list[str], list[list[Any]]]:
    """``runs.csv`` as a header and rows, finished runs only, in study order (pure)."""
    rel = set(study.relative)
    cols = list(_FIXED_COLS) + (["controller"] if study.anchor else []) + [c for n in study.varied
                                for c in ((n, f"{n}/nominal") if n in rel else (n,))]
    cols += list(_STATUS_COLS)
    mcols: list[str] = []
    for r in runs:
        rec = records.get(r.run_id)
        if rec is not None:
            mcols += [k for k in rec["metrics"] if k not in mcols]
    rows = []
    for r in runs:
        rec = records.get(r.run_id)
        if rec is None:
            continue
        vals = r.value_map
        row: list[Any] = [r.run_id, r.index, r.sample] + ([r.controller] if study.anchor else [])
        for n in study.varied:
            row.append(vals[n])
            if n in rel:
                row.append(vals[n] / nominal[n] if nominal.get(n) else None)
        row += [rec.get(c) for c in _STATUS_COLS]
        row += [rec["metrics"].get(c) for c in mcols]
        rows.append(row)
    return cols + mcols, rows


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return " ".join(str(v).split())


def write_table(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> Path:
    """Write a CSV atomically (``None`` and non-finite floats as empty cells)."""
    path = Path(path)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for row in rows:
        w.writerow([_cell(v) for v in row])
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    tmp.replace(path)
    return path


def read_journal(path: Path) -> list[dict]:
    """The records of ``runs.jsonl``; a torn last line (the process was killed) is dropped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # the write the kill interrupted
            raise StudyError(f"{path}: line {i + 1} is not valid JSON") from None
        if not line.endswith("\n"):
            break
        out.append(rec)
    return out


# ---------------------------------------------------------------------------------------------
# Figures (matplotlib, from the records)
# ---------------------------------------------------------------------------------------------


def _axis_label(study: Study, name: str) -> str:
    return f"{name} (x nominal)" if name in study.relative else name


def make_figures(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping],
                 out_dir: Path) -> list[Path]:
    """Heat map (2-D grid) or line (1-D grid) of the metric; histogram and CDF (Monte Carlo)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    out_dir = Path(out_dir)
    metric = study.metric
    paths = []
    anchor_runs = [r for r in runs if r.controller != "nfbc"]
    runs = [r for r in runs if r.controller == "nfbc"]

    def value(rec: Mapping | None) -> float:
        if rec is None or rec["status"] != "ok":
            return math.nan
        v = rec["metrics"].get(metric)
        return float(v) if _finite(v) else math.nan

    if len(study.grid) in (1, 2):
        shape = tuple(len(a.values) for a in study.grid)
        cells: dict[tuple[int, ...], list[float]] = {}
        bad: dict[tuple[int, ...], Counter] = {}
        for r in runs:
            rec = records.get(r.run_id)
            cells.setdefault(r.grid_index, []).append(value(rec))
            if rec is not None and rec["status"] != "ok":
                bad.setdefault(r.grid_index, Counter())[rec["status"]] += 1
        grid = np.full(shape, math.nan)
        for gi, vs in cells.items():
            fin = [v for v in vs if math.isfinite(v)]
            if fin:
                grid[gi] = float(np.median(fin))
        agg = "median over samples of " if study.samples is not None else ""
        fig, ax = plt.subplots(figsize=(7.0, 5.0), constrained_layout=True)
        if len(study.grid) == 2:
            ax_x, ax_y = study.grid[1], study.grid[0]
            fin = grid[np.isfinite(grid)]
            norm = None
            if fin.size and fin.min() > 0 and fin.max() / fin.min() > 20:
                norm = LogNorm(vmin=fin.min(), vmax=fin.max())
            cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.8")
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap,
                           norm=norm)
            fig.colorbar(im, ax=ax, label=f"{agg}{metric}")
            ax.set_xticks(range(len(ax_x.values)), [f"{v:g}" for v in ax_x.values])
            ax.set_yticks(range(len(ax_y.values)), [f"{v:g}" for v in ax_y.values])
            ax.set_xlabel(_axis_label(study, ax_x.name))
            ax.set_ylabel(_axis_label(study, ax_y.name))
            for (i, j), v in np.ndenumerate(grid):
                txt = f"{v:.3g}" if math.isfinite(v) else ""
                if (i, j) in bad:
                    txt = (txt + "\n" if txt else "") + ", ".join(
                        f"{n} {s}" for s, n in sorted(bad[(i, j)].items()))
                if txt:
                    light = math.isfinite(v) and float(im.norm(v)) > 0.6
                    ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                            color="k" if light or not math.isfinite(v) else "w")
            name = f"heatmap_{metric}.png"
        else:
            a = study.grid[0]
            xs = np.asarray([float(v) for v in a.values]) if all(
                _finite(v) for v in a.values) else np.arange(len(a.values))
            ax.plot(xs, grid, "o-")
            for gi, c in bad.items():
                ax.annotate(", ".join(f"{n} {s}" for s, n in sorted(c.items())),
                            (xs[gi[0]], np.nanmax(grid) if np.isfinite(grid).any() else 0),
                            fontsize=7, rotation=90, ha="center", va="bottom")
            ax.set_xlabel(_axis_label(study, a.name))
            ax.set_ylabel(f"{agg}{metric}")
            ax.grid(True, alpha=0.3)
            name = f"line_{metric}.png"
        n_bad = sum(sum(c.values()) for c in bad.values())
        ax.set_title(f"{study.name}: {metric} ({n_bad} of {len(runs)} runs not ok)")
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        paths.append(out_dir / name)

    if study.samples is not None:
        vals = np.asarray([value(records.get(r.run_id)) for r in runs])
        fin = np.sort(vals[np.isfinite(vals)])
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.0, 4.0), constrained_layout=True)
        if fin.size:
            logx = fin.min() > 0 and fin.max() / fin.min() > 20
            bins = (np.geomspace(fin.min(), fin.max(), 25) if logx
                    else min(25, max(5, fin.size // 3)))
            a1.hist(fin, bins=bins, color="C0", edgecolor="w")
            a2.step(fin, np.arange(1, fin.size + 1) / len(runs), where="post",
                    label="this controller" if anchor_runs else None)
            if anchor_runs:
                av = np.asarray([value(records.get(r.run_id)) for r in anchor_runs])
                af = np.sort(av[np.isfinite(av)])
                if af.size:
                    a2.step(af, np.arange(1, af.size + 1) / len(anchor_runs), where="post",
                            color="C3", ls="--", label=f"anchor: {study.anchor}")
                a2.legend(loc="lower right", fontsize=8)
            for p in (50, 95):
                q = float(np.percentile(fin, p))
                a2.axvline(q, color="0.5", ls=":", lw=1)
                a2.text(q, 0.02, f" p{p}", color="0.4", fontsize=8)
            if logx:
                a1.set_xscale("log")
                a2.set_xscale("log")
        n_done = sum(1 for r in runs if r.run_id in records)
        a1.set_xlabel(metric)
        a1.set_ylabel("runs")
        a2.set_xlabel(metric)
        a2.set_ylabel("fraction of all runs <= x")
        a2.set_ylim(0, 1)
        a2.grid(True, alpha=0.3)
        fig.suptitle(f"{study.name}: {fin.size} ok of {n_done} finished ({len(runs)} runs); "
                     "the CDF ends below 1 by the runs not ok")
        name = f"distribution_{metric}.png"
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths


# ---------------------------------------------------------------------------------------------
# One run, in this process (what each Dask task does)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTask:
    """Everything a worker needs for one run, FMU files aside (they travel as bytes).

    ``scenario`` has the run's start values applied; its FMU paths are replaced on the worker by
    the local copies of the files whose sha256 are ``fmu_sha``.
    """

    spec: RunSpec
    scenario: Scenario
    engine: str
    timeout: float
    divergence: Divergence
    fmu_sha: tuple[tuple[str, str], ...]  # (instance, sha256)


class RunTimeout(KeyboardInterrupt):
    """Raised from the master's progress callback: the master stops the run as interrupted."""


class _Deadline:
    """Progress callback of :func:`cosim.engine.run.run` that stops a run after ``seconds``."""

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.t_end = _time.perf_counter() + seconds
        self.fired = False

    def __call__(self, k: int, n: int) -> None:
        if _time.perf_counter() > self.t_end:
            self.fired = True
            raise RunTimeout(f"timeout after {self.seconds:g} s")


def _one_line(x: Any) -> str:
    return " ".join(str(x).split())


def _y_stats(out_dir: Path, scenario: Scenario) -> dict[str, Any] | None:
    from .engine.recorder import read_result

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # an empty result.csv (failed at initialisation)
            res = read_result(out_dir)
    except Exception:
        return None
    if scenario.metrics.y not in (res.dtype.names or ()):
        return None
    y = np.asarray(res[scenario.metrics.y], dtype=float)
    if y.size == 0:
        return {"max_abs_y": None, "finite": True}
    fin = np.isfinite(y)
    return {"max_abs_y": float(np.max(np.abs(y[fin]))) if fin.any() else None,
            "finite": bool(fin.all())}


def execute_run(task: RunTask, work_dir: Path | None = None) -> dict[str, Any]:
    """Run one co-simulation of a study in this process; never raises for a failing run.

    Returns the run's record (the line of ``runs.jsonl``) with the full ``summary`` of
    :func:`cosim.engine.run.run` under ``"summary"``. ``work_dir`` receives ``result.csv`` and
    ``summary.json`` (default: a temporary directory, removed afterwards).
    """
    from .engine.run import run
    from .scenario import bind

    t0, cpu0 = _time.perf_counter(), _time.process_time()
    spec = task.spec
    rec: dict[str, Any] = {
        "run_id": spec.run_id, "index": spec.index, "sample": spec.sample,
        "grid_index": list(spec.grid_index), "values": dict(spec.values),
        "controller": spec.controller, "status": "error", "message": None, "failed_instance": None, "steps_completed": 0,
        "steps": task.scenario.n_steps, "wall_time_s": None, "cpu_time_s": None,
        "worker": f"{os.uname().nodename}:{os.getpid()}", "metrics": {}, "summary": None,
    }
    tmp = None
    try:
        if work_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix=f"nfbc-run-{spec.run_id}-")
            work_dir = Path(tmp.name)
        algorithm = "jacobi" if task.engine == "libcosim" else None
        plan = bind(task.scenario, algorithm)
        deadline = _Deadline(task.timeout)
        outcome, summary = run(plan, work_dir, engine=task.engine, progress=deadline)
        metrics = summary.get("metrics") or {}
        y_stats = _y_stats(work_dir, task.scenario)
        status, message = classify(outcome.status, outcome.message, deadline.fired, metrics,
                                   y_stats, task.divergence)
        if status == "timeout":
            message = (f"no result within {task.timeout:g} s (stopped after "
                       f"{outcome.steps_completed} of {task.scenario.n_steps} steps)")
        rec.update(status=status, message=message, failed_instance=outcome.failed_instance,
                   steps_completed=outcome.steps_completed,
                   metrics={**flatten_metrics(metrics),
                            "max_abs_y": (y_stats or {}).get("max_abs_y"),   # whole run
                            "real_time_factor": summary.get("real_time_factor")},
                   summary=summary)
    except Exception as exc:  # setup failures (bind, unwritable temp dir ...) are the run's
        rec.update(status="error", message=_one_line(f"{type(exc).__name__}: {exc}"))
    finally:
        if tmp is not None:
            tmp.cleanup()
    rec["wall_time_s"] = _time.perf_counter() - t0
    rec["cpu_time_s"] = _time.process_time() - cpu0  # this worker process, all its threads
    return rec


def _fmu_cache_dir() -> Path:
    """This worker's FMU cache: inside the Dask worker's local directory (removed with it)."""
    try:
        from distributed import get_worker

        base = Path(get_worker().local_directory)
    except (ImportError, ValueError):
        base = Path(tempfile.gettempdir()) / f"nfbc-sweep-{os.getpid()}"
    return base / "nfbc-fmus"


def _materialise(blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict[str, Path]:
    """Write each FMU (sha256 -> bytes) once into the worker's cache; sha256 -> local path."""
    out = {}
    for sha, data in blobs.items():
        path = _fmu_cache_dir() / sha / names[sha]
        if not path.is_file():
            if hashlib.sha256(data).hexdigest() != sha:
                raise RuntimeError(f"FMU bytes do not match their sha256 {sha[:12]}")
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            tmp.replace(path)
        out[sha] = path
    return out


_RUN_LOCK = threading.Lock()


def _dask_execute(task: RunTask, blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict:
    """The Dask task: FMU bytes to local files, then :func:`execute_run`.

    One run per process at a time, even on a worker with several threads: pythonfmu FMUs share
    the process's interpreter and module cache.
    """
    with _RUN_LOCK:
        return _execute_shipped(task, blobs, names)


def _execute_shipped(task: RunTask, blobs: Mapping[str, bytes], names: Mapping[str, str]) -> dict:
    try:
        local = _materialise({sha: blobs[sha] for _, sha in task.fmu_sha}, names)
        fmus = tuple(FmuSpec(f.name, local[dict(task.fmu_sha)[f.name]])
                     for f in task.scenario.fmus)
        task = replace(task, scenario=replace(task.scenario, fmus=fmus))
    except Exception as exc:
        return {"run_id": task.spec.run_id, "status": "error",
                "message": _one_line(f"FMU files: {type(exc).__name__}: {exc}")}
    return execute_run(task)


def _probe() -> dict[str, Any]:
    """Run on a worker before the study: can it import what the runs need?"""
    import fmpy  # noqa: F401

    from .engine import run  # noqa: F401

    return {"pid": os.getpid(), "fmpy": fmpy.__version__}


# ---------------------------------------------------------------------------------------------
# Preparation (client side, no Dask)
# ---------------------------------------------------------------------------------------------


def _sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def nominal_values(scenario: Scenario, names: Iterable[str]) -> dict[str, float]:
    """Nominal value of each ``instance.variable``: the scenario's start value, else the FMU's.

    Raises :class:`StudyError` for a name with no numeric nominal value.
    """
    from .scenario import read_model

    start = {f"{i}.{v}": x for (i, v), x in scenario.start}
    models: dict[str, Any] = {}
    out = {}
    for name in names:
        ft = fault_target(name)
        if ft is not None:
            if ft[0] >= len(scenario.faults):
                raise StudyError(f"'{name}': the scenario has {len(scenario.faults)} fault(s)")
            x = getattr(scenario.faults[ft[0]], ft[1])
        elif name in start:
            x = start[name]
        else:
            inst, _, var = name.partition(".")
            spec = next((f for f in scenario.fmus if f.name == inst), None)
            if spec is None:
                raise StudyError(f"'{name}': the scenario has no instance '{inst}'")
            if inst not in models:
                models[inst] = read_model(spec.path, inst)
            v = next((v for v in models[inst].md.modelVariables if v.name == var), None)
            if v is None:
                raise StudyError(f"'{name}': {spec.path.name} has no variable '{var}'")
            x = v.start
        try:
            xf = float(x)
        except (TypeError, ValueError):
            xf = math.nan
        if isinstance(x, bool) or not math.isfinite(xf):
            raise StudyError(f"'{name}' has no finite numeric nominal value ({x!r}); give "
                             "absolute values instead of relative ones")
        out[name] = xf
    return out


@dataclass
class Prepared:
    """A study resolved against its base scenario and FMUs, ready to run."""

    study: Study
    base: Scenario
    runs: list[RunSpec]
    nominal: dict[str, float]
    fmu_sha: dict[str, str]  # instance -> sha256
    fmu_files: dict[str, Path]  # sha256 -> client-side path
    fingerprint: str
    manifest: dict[str, Any]
    anchor_fmu: Path | None = None  # the anchor controller's FMU (client side)
    anchor_sha: str | None = None

    def task(self, spec: RunSpec) -> RunTask:
        items = self.study.fixed + spec.values
        sets = [(tuple(n.split(".", 1)), v) for n, v in items if fault_target(n) is None]
        sc = with_overrides(self.base, sets)
        faults = list(sc.faults)
        for n, v in items:
            ft = fault_target(n)
            if ft is not None:
                faults[ft[0]] = replace(faults[ft[0]], **{ft[1]: v})
        sc = replace(sc, faults=tuple(faults))
        sha = dict(self.fmu_sha)
        if spec.controller != "nfbc":
            from .compare import CONTROLLERS, for_controller

            try:
                sc, _ = for_controller(sc, CONTROLLERS[spec.controller], fmu_path=self.anchor_fmu)
            except ScenarioError as exc:
                raise StudyError(f"{self.study.name}: anchor '{spec.controller}': {exc}") from None
            sha["controller"] = self.anchor_sha
        return RunTask(spec, sc, self.study.engine, self.study.timeout, self.study.divergence,
                       tuple(sha.items()))


def _check_fault_value(name: str, field_: str, v: Any, where: str) -> None:
    if field_ == "noise_std":
        ok = _finite(v) and v >= 0
        rule = "a number >= 0"
    else:
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
        rule = "an integer >= 0"
    if not ok:
        raise StudyError(f"'{name}' must be {rule}; {where} gets {v!r}")


def _check_value_types(plan: Any, study: Study, runs: Sequence[RunSpec]) -> None:
    refs = {r.qualified: r for r, _ in plan.start}
    for name, v in study.fixed:
        ft = fault_target(name)
        if ft is not None:
            _check_fault_value(name, ft[1], v, "[set]")
    for name in study.varied:
        ft = fault_target(name)
        if ft is not None:
            for spec in runs:
                _check_fault_value(name, ft[1], spec.value_map[name], f"run {spec.index}")
            continue
        ref = refs[name]
        for spec in runs:
            v = spec.value_map[name]
            ok = ((ref.type == "Real" and isinstance(v, (int, float)) and not isinstance(v, bool))
                  or (ref.type in ("Integer", "Enumeration") and isinstance(v, int)
                      and not isinstance(v, bool))
                  or (ref.type == "Boolean" and isinstance(v, bool))
                  or (ref.type == "String" and isinstance(v, str)))
            if not ok:
                raise StudyError(f"'{name}' is {ref.type}, so its values must match; run "
                                 f"{spec.index} gets {v!r}")


def base_scenario(study: Study, root: Path | None = None,
                  stop_time: float | None = None) -> Scenario:
    """The study's base scenario with its stop time (``stop_time`` wins) and engine's algorithm;
    FMU paths relative to ``root`` (default: the project). Checks that the FMU files are FMUs."""
    from .scenario import parse_scenario, read_model

    base = load_scenario(study.scenario, root=root)
    if study.faults:  # validated by the scenario module, against the base's connections
        data = tomllib.loads(Path(study.scenario).read_text(encoding="utf-8"))
        data["faults"] = list(data.get("faults", [])) + [dict(f) for f in study.faults]
        ctx = study.source.name if study.source is not None else study.name
        try:
            base = parse_scenario(data, name=base.name, source=base.source, root=root)
        except ScenarioError as exc:
            raise StudyError(f"{ctx}: [[faults]]: {exc}") from None
    if base.faults and study.engine != "fmpy":
        raise StudyError(f"{study.name}: sensor faults are injected by the fmpy engine only")
    n_faults = len(base.faults)
    for name in study.varied + tuple(n for n, _ in study.fixed):
        ft = fault_target(name)
        if ft is not None and ft[0] >= n_faults:
            raise StudyError(f"{study.name}: '{name}': the scenario has {n_faults} fault(s) "
                             "(faults[0] is the first; add [[faults]] to the study)")
    st = stop_time if stop_time is not None else study.stop_time
    algorithm = "jacobi" if study.engine == "libcosim" else None
    try:
        base = with_overrides(base, stop_time=st, algorithm=algorithm, step=study.step)
    except ScenarioError as exc:
        raise StudyError(f"{study.name}: {exc}") from None
    for f in base.fmus:  # one-line errors for missing or broken files, before any Dask
        read_model(f.path, f.name)
    return base


def anchor_fmu_path(study: Study, root: Path | None = None) -> Path | None:
    """The FMU of the study's anchor controller (``dist/...`` of cosim.compare), or None."""
    if not study.anchor:
        return None
    from .compare import CONTROLLERS
    from .scenario import PROJECT_ROOT, read_model

    path = Path(root or PROJECT_ROOT) / CONTROLLERS[study.anchor].fmu
    read_model(path, f"{study.anchor} anchor")   # a one-line error when it is missing
    return path


def prepare(study: Study, base: Scenario, anchor_fmu: Path | None = None) -> Prepared:
    """Expand the runs of ``study`` on ``base`` (:func:`base_scenario`), fingerprint the study,
    and check that its first run binds and every varied value fits its variable's type.
    ``anchor_fmu``: the anchor controller's FMU (default: :func:`anchor_fmu_path`)."""
    from .scenario import bind

    algorithm = "jacobi" if study.engine == "libcosim" else None
    nominal = nominal_values(base, study.relative)
    runs = expand(study, nominal)
    fmu_sha, files = {}, {}
    for f in base.fmus:
        sha = _sha256_bytes(Path(f.path).read_bytes())
        fmu_sha[f.name] = sha
        files[sha] = Path(f.path)
    prep = Prepared(study, base, runs, nominal, fmu_sha, files, "", {})
    if study.anchor:
        path = Path(anchor_fmu) if anchor_fmu is not None else anchor_fmu_path(study)
        prep.anchor_fmu, prep.anchor_sha = path, _sha256_bytes(path.read_bytes())
        files[prep.anchor_sha] = path
        bind(prep.task(next(r for r in runs if r.controller != "nfbc")).scenario, algorithm)
    first = prep.task(runs[0])
    plan = bind(first.scenario, algorithm)
    _check_value_types(plan, study, runs)
    scenario_text = Path(study.scenario).read_text(encoding="utf-8")
    ident = {
        "scenario_sha256": _sha256_bytes(scenario_text.encode()),
        "stop_time": base.stop_time,
        "engine": study.engine,
        "fixed": [[n, v] for n, v in study.fixed],
        "divergence": [study.divergence.max_abs_e, study.divergence.max_abs_y],
        "faults": [_plain(dataclasses.asdict(f)) for f in base.faults],
        **({"step": study.step} if study.step is not None else {}),
        "fmus": fmu_sha,
        "anchor": [study.anchor, prep.anchor_sha] if study.anchor else None,
    }
    prep.fingerprint = _sha256_bytes(_canonical(ident).encode())[:16]
    prep.manifest = {
        "study": study.name,
        "study_file": str(study.source) if study.source else None,
        "study_text": (study.source.read_text(encoding="utf-8") if study.source else None),
        "fingerprint": prep.fingerprint,
        "identity": ident,
        "scenario_file": str(study.scenario),
        "fmu_files": {inst: str(files[sha]) for inst, sha in fmu_sha.items()},
        "fmu_sources": {f.name: str(f.path) for f in base.fmus},
        "nominal": nominal,
        "runs": len(runs),
    }
    return prep


# ---------------------------------------------------------------------------------------------
# The study runner (Dask plumbing)
# ---------------------------------------------------------------------------------------------


class _Outputs:
    """The output directory: journal, per-run summaries, table, aggregate, figures."""

    def __init__(self, prep: Prepared, out_dir: Path, resume: bool):
        from .engine.recorder import write_summary

        self._write_summary = write_summary
        self.prep = prep
        self.dir = Path(out_dir)
        if self.dir.exists() and not self.dir.is_dir():
            raise StudyError(f"--out {self.dir} exists and is not a directory")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.journal = self.dir / "runs.jsonl"
        manifest = self.dir / "manifest.json"
        old = read_journal(self.journal)
        _check_out_dir(self.dir, resume)
        if resume and manifest.exists():
            try:
                was = json.loads(manifest.read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                was = {}
            if was.get("fingerprint") != prep.fingerprint:
                a, b = was.get("identity", {}), prep.manifest["identity"]
                diff = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)] or ["?"]
                raise StudyError(f"--resume: {self.dir} holds a study with another "
                                 f"{', '.join(diff)} (base scenario, stop time, engine, [set], "
                                 "[[faults]], [divergence] and FMUs must be the same); use "
                                 "another --out")
        # drop a torn last line, keep the valid records
        body = "".join(json.dumps(r, allow_nan=False) + "\n" for r in old)
        if self.journal.exists() and self.journal.read_text(encoding="utf-8") != body:
            tmp = self.journal.with_name("runs.jsonl.tmp")
            tmp.write_text(body, encoding="utf-8")
            tmp.replace(self.journal)
        ids = {r.run_id for r in prep.runs}
        self.records: dict[str, dict] = {r["run_id"]: r for r in old if r.get("run_id") in ids}
        body = dict(prep.manifest)
        body["fmu_files"] = {inst: os.path.relpath(p, self.dir)
                             for inst, p in body["fmu_files"].items()}
        tmp = manifest.with_name("manifest.json.tmp")
        tmp.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
        tmp.replace(manifest)
        self._fh = open(self.journal, "a", encoding="utf-8")
        self._last_table = 0.0

    def record(self, rec: dict) -> None:
        """Persist one finished run (journal first: it is what --resume trusts)."""
        summary = rec.pop("summary", None)
        rec = _plain(rec)
        self._fh.write(json.dumps(rec, allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.records[rec["run_id"]] = rec
        if summary is not None:
            run_dir = self.dir / "runs" / rec["run_id"]
            run_dir.mkdir(parents=True, exist_ok=True)
            self._write_summary(run_dir, summary)
        if _time.monotonic() - self._last_table > 2.0:
            self.write_table()

    def write_table(self) -> Path:
        self._last_table = _time.monotonic()
        header, rows = table(self.prep.study, self.prep.runs, self.records, self.prep.nominal)
        return write_table(self.dir / "runs.csv", header, rows)

    def finish(self, figures: bool, extra: Mapping[str, Any]) -> dict:
        self._fh.close()
        self.write_table()
        agg = aggregate(self.prep.study, self.prep.runs, self.records)
        agg.update(extra)
        agg["figures"] = []
        if figures and self.records:
            try:
                agg["figures"] = [p.name for p in make_figures(
                    self.prep.study, self.prep.runs, self.records, self.dir)]
            except Exception as exc:  # a figure is not worth losing the aggregate
                agg["figures_error"] = _one_line(exc)
        path = self.dir / "study.json"
        tmp = path.with_name("study.json.tmp")
        tmp.write_text(json.dumps(_plain(agg), indent=2, allow_nan=False) + "\n",
                       encoding="utf-8")
        tmp.replace(path)
        return agg


def _check_out_dir(out_dir: Path, resume: bool) -> None:
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise StudyError(f"--out {out_dir} exists and is not a directory")
    n = len(read_journal(out_dir / "runs.jsonl"))
    if n and not resume:
        raise StudyError(f"{out_dir} holds {n} finished runs of a study: add --resume to "
                         "continue it, or choose another --out")


def _snapshot_fmus(out_dir: Path, base: Scenario, resume: bool,
                   say: Callable[[str], None]) -> Scenario:
    """``base`` running on the study's own copies of its FMUs, ``DIR/fmus/<sha256>/<file>``.

    A new study copies the scenario's FMU files (read once: a rebuild of ``dist/`` during the
    study changes nothing); ``--resume`` runs on the copies the study started with, so the
    remaining runs use the same FMUs as the finished ones.
    """
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, resume)
    manifest = out_dir / "manifest.json"
    if resume and manifest.exists():
        try:
            files = json.loads(manifest.read_text(encoding="utf-8")).get("fmu_files", {})
        except (OSError, json.JSONDecodeError):
            files = {}
        paths = {inst: out_dir / rel for inst, rel in files.items()}
        if {f.name for f in base.fmus} == set(paths) and all(p.is_file() for p in paths.values()):
            changed = [f.name for f in base.fmus
                       if _sha256_bytes(Path(f.path).read_bytes())
                       != _sha256_bytes(paths[f.name].read_bytes())]
            if changed:
                say(f"resuming on the study's copies of the FMUs ({out_dir / 'fmus'}); the "
                    f"scenario's files of {', '.join(changed)} have changed since")
            return replace(base, fmus=tuple(FmuSpec(f.name, paths[f.name]) for f in base.fmus))
    fmus = []
    for f in base.fmus:
        data = Path(f.path).read_bytes()
        dest = out_dir / "fmus" / _sha256_bytes(data)[:16] / Path(f.path).name
        if not dest.is_file():
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".tmp")
            tmp.write_bytes(data)
            tmp.replace(dest)
        fmus.append(FmuSpec(f.name, dest))
    return replace(base, fmus=tuple(fmus))


class _Bar:
    """Runs done / failed / remaining (tqdm on stderr)."""

    def __init__(self, total: int, done: int, failed: int, label: str):
        import sys

        from tqdm import tqdm

        self.failed = failed
        self.total = total
        self._bar = tqdm(total=total, initial=done, desc=label, unit="run", file=sys.stderr,
                         dynamic_ncols=True, mininterval=0.5, smoothing=0.1)
        self._post()

    def _post(self) -> None:
        n = self._bar.n
        self._bar.set_postfix_str(f"done {n}, failed {self.failed}, remaining {self.total - n}")

    def update(self, failed: bool) -> None:
        self.failed += bool(failed)
        n = self._bar.n + 1
        self._bar.set_postfix_str(f"done {n}, failed {self.failed}, remaining {self.total - n}",
                                  refresh=False)
        self._bar.update(1)

    def close(self) -> None:
        self._bar.close()


def _connect(scheduler: str | None, workers: int | None, dashboard_address: str):
    """A Client on ``scheduler``, or on a new LocalCluster of one process per worker."""
    import logging

    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise StudyError(f"cannot connect to the Dask scheduler {scheduler}: "
                             f"{_one_line(exc)}") from None
        return client, None
    n = workers if workers is not None else (os.cpu_count() or 1)
    # a run that kills its worker is retried once on another, then recorded as crashed; run
    # failures are in the records, the workers' own log lines (heartbeats failing while the
    # cluster shuts down) would only clutter the output
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                               dashboard_address=dashboard_address,
                               silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def _dashboard(client: Any) -> str | None:
    try:
        import bokeh  # noqa: F401
    except ImportError:
        return None
    try:
        return client.dashboard_link
    except Exception:
        return None


def run_study(study: Study, out_dir: Path, *, root: Path | None = None,
              scheduler: str | None = None, workers: int | None = None, resume: bool = False,
              stop_time: float | None = None, progress: bool = True, figures: bool = True,
              dashboard_address: str = ":8787", hard_grace: float = 60.0,
              log: Callable[[str], None] | None = None) -> dict:
    """Run every (remaining) run of ``study`` on Dask; write ``out_dir``; return the aggregate.

    Parameters
    ----------
    scheduler : str, optional
        Address of an existing Dask scheduler (``tcp://host:port``); default: a ``LocalCluster``
        of ``workers`` processes (default: one per core), one thread each (pythonfmu FMUs share
        one interpreter per process: one co-simulation per process at a time).
    resume : bool
        Skip the runs already in ``out_dir/runs.jsonl`` (the study must be the same, see
        :class:`_Outputs`).
    hard_grace : float
        [s] A run still unfinished ``2 timeout + hard_grace`` after it was first seen
        processing is cancelled and its worker restarted (it is stuck inside one FMU call).

    A KeyboardInterrupt (Ctrl-C, SIGTERM in the CLI) stops the study: the finished runs stay in
    ``out_dir``, study.json says ``"complete": false``, and the interrupt is re-raised.
    """
    say = log or (lambda s: None)
    base = _snapshot_fmus(out_dir, base_scenario(study, root, stop_time), resume, say)
    anchor = anchor_fmu_path(study, root)
    if anchor is not None:   # the study's own copy, like the base scenario's FMUs
        data = anchor.read_bytes()
        dest = Path(out_dir) / "fmus" / _sha256_bytes(data)[:16] / anchor.name
        if not dest.is_file():
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(data)
        anchor = dest
    prep = prepare(study, base, anchor)
    outputs = _Outputs(prep, out_dir, resume)
    pending = [r for r in prep.runs if r.run_id not in outputs.records]
    n_failed0 = sum(1 for r in outputs.records.values() if r["status"] != "ok")
    say(f"{study.name}: {len(prep.runs)} runs, {len(outputs.records)} already done, "
        f"{len(pending)} to run")
    extra: dict[str, Any] = {"scheduler": scheduler, "workers": None, "dashboard": None,
                             "wall_time_s": None}
    if not pending:
        return outputs.finish(figures, extra)

    from distributed import wait

    t_start = _time.perf_counter()
    client = cluster = None
    bar = None
    futures: dict[Any, RunSpec] = {}
    interrupted = False
    try:
        client, cluster = _connect(scheduler, workers, dashboard_address)
        client.wait_for_workers(1, timeout=120)
        info = client.scheduler_info(n_workers=-1)["workers"]
        n_workers = len(info)
        extra.update(workers=n_workers, dashboard=_dashboard(client),
                     scheduler=client.scheduler.address)
        say(f"scheduler {client.scheduler.address}, {n_workers} workers; dashboard: "
            f"{extra['dashboard'] or 'not available (install bokeh)'}")
        if any(w.get("nthreads", 1) > 1 for w in info.values()):
            say("note: some workers have several threads; each worker process runs one "
                "co-simulation at a time (start workers with --nthreads 1)")
        try:
            client.submit(_probe, pure=False).result(timeout=120)
        except Exception as exc:
            raise StudyError(f"a Dask worker cannot run the study (is nfbc installed on the "
                             f"workers?): {_one_line(f'{type(exc).__name__}: {exc}')}") from None
        # the FMUs travel as bytes, replicated to every worker, cached there by sha256
        blobs = client.scatter({sha: p.read_bytes() for sha, p in prep.fmu_files.items()},
                               broadcast=True, hash=False)
        names = {sha: p.name for sha, p in prep.fmu_files.items()}
        token = os.urandom(4).hex()
        for spec in pending:
            f = client.submit(_dask_execute, prep.task(spec), blobs, names,
                              key=f"nfbc-run-{spec.run_id}-{token}", pure=False, retries=0)
            futures[f] = spec
        if progress:
            try:
                bar = _Bar(len(prep.runs), len(outputs.records), n_failed0, study.name)
            except ImportError:
                bar = None
        first_seen: dict[str, float] = {}
        hard = 2.0 * study.timeout + hard_grace
        while futures:
            try:
                done = wait(list(futures), timeout=1.0, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                done = set()
            for f in done:
                spec = futures.pop(f)
                rec = _collect(f, spec)
                outputs.record(rec)
                if bar is not None:
                    bar.update(rec["status"] != "ok")
            if futures and math.isfinite(hard):
                _hard_timeouts(client, futures, first_seen, hard, outputs, bar)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        if bar is not None:
            bar.close()
        if client is not None:
            try:
                if futures:
                    client.cancel(list(futures))
            except Exception:
                pass
            client.close()
        if cluster is not None:
            cluster.close()
        extra["wall_time_s"] = _time.perf_counter() - t_start
        extra["interrupted"] = interrupted
        agg = outputs.finish(figures and not interrupted, extra)
    return agg


def _collect(f: Any, spec: RunSpec) -> dict:
    """A finished future's record; a task that raised (its worker died) becomes ``crashed``."""
    base = {"run_id": spec.run_id, "index": spec.index, "sample": spec.sample,
            "controller": spec.controller,
            "grid_index": list(spec.grid_index), "values": dict(spec.values),
            "failed_instance": None, "steps_completed": None, "steps": None,
            "wall_time_s": None, "cpu_time_s": None, "worker": None, "metrics": {}}
    if f.status == "finished":
        rec = f.result()
        if "index" not in rec:  # _dask_execute's short error record
            rec = {**base, **rec}
        return rec
    try:
        exc = f.exception()
    except Exception as e:  # cancelled by someone else
        exc = e
    return {**base, "status": "crashed", "message": _one_line(f"{type(exc).__name__}: {exc}")}


def _hard_timeouts(client: Any, futures: dict, first_seen: dict[str, float], hard: float,
                   outputs: _Outputs, bar: _Bar | None) -> None:
    """Cancel runs stuck for longer than ``hard`` seconds and restart their workers."""
    now = _time.monotonic()
    try:
        processing = client.processing()
    except Exception:
        return
    by_key = {f.key: f for f in futures}
    stuck_workers = set()
    for worker, keys in processing.items():
        for key in keys:
            if key not in by_key:
                continue
            t = first_seen.setdefault(key, now)
            if now - t > hard:
                f = by_key[key]
                spec = futures.pop(f)
                client.cancel([f])
                rec = _collect(f, spec)
                rec.update(status="timeout", worker=worker,
                           message=f"no result within {hard:g} s (stuck inside an FMU call; "
                                   "the run was cancelled and its worker restarted)")
                outputs.record(rec)
                if bar is not None:
                    bar.update(True)
                stuck_workers.add(worker)
    if stuck_workers:
        for w in stuck_workers:
            for key in processing.get(w, ()):
                first_seen.pop(key, None)
        try:
            client.restart_workers(list(stuck_workers), raise_for_error=False)
        except Exception:
            pass
