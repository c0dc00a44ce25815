"""Controller configurations as TOML files: the plant structure of class (1) and the design parameters.

A file describes any plant of class (1) of order m >= 2::

    name = "flexible-joint"

    [structure]
    m = 4
    names = ["y", "y'", "y''", "y'''"]        # optional
    f = [0.0, 0.0, 0.0, "alpha"]              # a number: known f_i; a string: an identified network
    g = [1.0, 1.0, 1.0, "beta"]

    [networks.alpha]                          # one table per identified function
    premises = [{ signal = 1, centers = [-1.5, 0.0, 1.5], widths = [0.75, 0.75, 0.75], exponents = [2, 2, 2] }]
    rules = "grid"                            # or "paired"
    consequent_signals = [1, 2, 3, 4]
    consequent_scales = [1.0, 0.5, 0.2, 0.05]
    order = 1
    output_scale = 1e4
    prior = 0.0
    # lower = ..., upper = ...                # bounds of the function (required for g)

    [parameters]                              # any ControllerConfig field; per-step vectors may be
    c = 20.0                                  # one number (used for every step) or m numbers
    eta = 0.01

Missing per-step vectors take the default's value at every step, ``vsc_steps`` defaults to the last
step and ``L`` to the binomial coefficients of ``(s + 1)^n`` (a Hurwitz choice), ``n = m (+1 with the
extended state)``. The tables' keys and types are validated by a schema (msgspec structs: unknown keys,
missing keys and wrong types are refused with the key path, the value and the rule), the rest by
the same rules as :class:`ControllerConfig`.
"""
# No `from __future__ import annotations` here: msgspec resolves the structs' annotations, and
# string annotations would be looked up in sys.modules under this module's name, which an FMU's
# bundled copy is not registered under (cosim/build.py keeps it under a private name).
import functools
import math
import re
import tomllib
from dataclasses import fields
from math import comb
from pathlib import Path
from typing import Any

import msgspec

from .anfis import AnfisSpec, MembershipSet
from .configs import ControllerConfig
from .errors import ConfigError
from .limits import check_count
from .parameters import VECTORS
from .structure import Identified, Known, PlantStructure

__all__ = ["DEFAULT_CONFIG_FILE", "default_config", "load_config", "parse_config"]

# ---- the file's schema (msgspec): the tables, their keys and types ---------------------------
class _Premise(msgspec.Struct, forbid_unknown_fields=True):
    signal: int
    centers: list[float]
    widths: list[float]
    exponents: list[float]


class _Network(msgspec.Struct, forbid_unknown_fields=True):
    premises: list[_Premise] = []
    rules: str = "grid"
    consequent_signals: list[int] = []
    consequent_scales: list[float] = []
    order: int = 1
    output_scale: float = 1.0
    prior: float = 0.0
    lower: float = -math.inf
    upper: float = math.inf


class _Structure(msgspec.Struct, forbid_unknown_fields=True):
    m: Any = None                 # checked by check_count (its message names the bounds)
    f: Any = None                 # checked below: m entries, each a number or a network name
    g: Any = None
    names: list[str] = []
    as_printed: bool = False


class _File(msgspec.Struct, forbid_unknown_fields=True):
    structure: _Structure
    name: str = "custom"
    networks: dict[str, Any] = {}       # each one a _Network (converted one by one: msgspec's
    parameters: dict[str, Any] = {}     # paths do not name a dict's keys); parameters' keys are
                                        # checked against ControllerConfig's fields


# the table at each path inside a converted one (for "allowed:" in an unknown-key message)
_TABLES = {_File: ((re.compile(r"structure"), _Structure), (re.compile(r""), _File)),
           _Network: ((re.compile(r"premises\[\d+\]"), _Premise), (re.compile(r""), _Network))}


def load_config(path) -> ControllerConfig:
    """Read and validate a controller configuration file (see the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read configuration ({exc.strerror})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        return parse_config(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _unknown(where: str, keys, allowed) -> None:
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(extra)} (allowed: {', '.join(sorted(allowed))})")


def _convert(data, cls, prefix: str = ""):
    """``data`` as an instance of the schema ``cls``, or ConfigError in the words of the rest of
    the file's checks: the key path (``prefix``, tables dotted, list positions 1-based), the value
    found there, and the rule."""
    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as exc:
        raise _schema_error(exc, data, cls, prefix) from None


def _schema_error(exc: msgspec.ValidationError, data, cls, prefix: str) -> ConfigError:
    text = str(exc)
    rule, _, where = text.partition(" - at `$")
    where = where.rstrip("`")
    inner = re.sub(r"\[(\d+)\]", lambda mo: f"[{int(mo.group(1)) + 1}]", where).lstrip(".")
    path = ".".join(p for p in (prefix, inner) if p)
    mo = re.fullmatch(r"Object contains unknown field `(.+)`", rule)
    if mo:
        table = next(c for pat, c in _TABLES[cls] if pat.fullmatch(inner))
        return ConfigError(f"{path or 'configuration'}: unknown key(s) {mo.group(1)} "
                           f"(allowed: {', '.join(sorted(table.__struct_fields__))})")
    mo = re.fullmatch(r"Object missing required field `(.+)`", rule)
    if mo:
        if not path and mo.group(1) == "structure":
            return ConfigError("configuration: missing [structure] (order m and the f, g lists)")
        return ConfigError(f"{path or 'configuration'}: missing {mo.group(1)}")
    value = data
    for key in re.findall(r"\.?([^.\[\]]+)|\[(\d+)\]", where) if where else ():
        name, index = key
        try:
            value = value[int(index)] if index else value[name]
        except (KeyError, IndexError, TypeError, ValueError):
            value = None
            break
    rule = rule.replace("`", "")
    if rule.startswith("Expected "):
        expected, sep, got = rule[len("Expected "):].partition(", got ")
        words = {"array": "a list", "object": "a table", "float": "a number", "int": "an integer",
                 "str": "a string", "bool": "a boolean"}
        rule = "must be " + " | ".join(words.get(w, w) for w in expected.split(" | ")) + sep + got
    return ConfigError(f"{path}={value!r}: {rule}" if path else f"configuration: {rule}")


def _network(spec: _Network) -> Identified:
    premises = tuple(MembershipSet(p.signal, tuple(p.centers), tuple(p.widths), tuple(p.exponents))
                     for p in spec.premises)
    anfis = AnfisSpec(premises=premises, rules=spec.rules,
                      consequent_signals=tuple(spec.consequent_signals),
                      consequent_scales=tuple(spec.consequent_scales), order=spec.order,
                      output_scale=spec.output_scale)
    return Identified(anfis, prior=spec.prior, lower=spec.lower, upper=spec.upper)


def parse_config(data: dict) -> ControllerConfig:
    """Build a :class:`ControllerConfig` from the parsed TOML tables: the tables' keys and types
    by the schema above (msgspec), the structure's consistency and the parameters by the rules of
    :class:`ControllerConfig`."""
    if not isinstance(data, dict):
        raise ConfigError(f"configuration: must be a table, not {type(data).__name__}")
    doc = _convert(data, _File)
    st = doc.structure
    m = st.m
    check_count("structure.m", m, "m")
    nets = {name: _convert(spec, _Network, f"networks.{name}") for name, spec in doc.networks.items()}
    used = set()
    funcs = {}
    for kind in ("f", "g"):
        entries = getattr(st, kind)
        if not isinstance(entries, list) or len(entries) != m:
            raise ConfigError(f"structure.{kind}={entries!r}: needs {m} entries, each a known value "
                              "(number) or the name of an identified network (string)")
        out = []
        for i, v in enumerate(entries, 1):
            if isinstance(v, bool) or not isinstance(v, (int, float, str)):
                raise ConfigError(f"structure.{kind}[{i}]={v!r}: must be a number (known) or a network name")
            if isinstance(v, str):
                if v not in nets:
                    raise ConfigError(f"structure.{kind}[{i}]={v!r}: no [networks.{v}] table "
                                      "(every identified function needs its network)")
                used.add(v)
                out.append(_network(nets[v]))
            else:
                out.append(Known(float(v)))
        funcs[kind] = tuple(out)
    unused = sorted(set(nets) - used)
    if unused:
        raise ConfigError(f"networks: {', '.join(unused)} defined but not used by structure.f or structure.g")
    if not any(isinstance(fn, Identified) for fn in funcs["f"] + funcs["g"]):
        raise ConfigError("structure: nothing is identified (every f_i, g_i known): "
                          "this controller needs at least one identified function")
    structure = PlantStructure(m=m, f=funcs["f"], g=funcs["g"], names=tuple(st.names),
                               as_printed=st.as_printed)
    params = dict(doc.parameters)
    allowed = {f.name for f in fields(ControllerConfig)} - {"name", "structure"}
    _unknown("parameters", params, allowed)
    defaults = ControllerConfig.__dataclass_fields__
    for vec in VECTORS:
        if vec == "L":
            continue
        v = params.get(vec, defaults[vec].default[0])
        params[vec] = tuple(float(x) for x in v) if isinstance(v, list) else (float(v),) * m
    extended = bool(params.get("extended", defaults["extended"].default))
    n = m + 1 if extended else m
    params["L"] = tuple(float(x) for x in params.get("L", [comb(n, k) for k in range(1, n + 1)]))
    params["vsc_steps"] = tuple(int(s) for s in params.get("vsc_steps", [m]))
    if isinstance(params.get("vsc_weights"), list):
        params["vsc_weights"] = tuple(float(w) for w in params["vsc_weights"])
    for key, val in params.items():
        if isinstance(val, list):
            raise ConfigError(f"parameters.{key}={val!r}: must be a single value")
    return ControllerConfig(name=doc.name, structure=structure, **params)


DEFAULT_CONFIG_FILE = Path(__file__).resolve().parent.parent / "configs" / "flexible_joint.toml"


@functools.lru_cache(maxsize=1)
def default_config() -> ControllerConfig:
    """The configuration users get: ``fmu_src/configs/flexible_joint.toml`` (normal form, filter
    identification, commissioning).

    Read once per process and cached (the object is immutable): an FMU whose resources folder is
    removed after its first instance keeps working.
    """
    return load_config(DEFAULT_CONFIG_FILE)
