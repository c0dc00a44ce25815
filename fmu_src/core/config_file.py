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
extended state)``. Everything is validated by the same rules as :class:`ControllerConfig`; unknown keys
are refused.
"""
from __future__ import annotations

import functools
import math
import tomllib
from dataclasses import fields
from math import comb
from pathlib import Path

from .anfis import AnfisSpec, MembershipSet
from .configs import ControllerConfig
from .errors import ConfigError
from .limits import check_count
from .parameters import VECTORS
from .structure import Identified, Known, PlantStructure

__all__ = ["DEFAULT_CONFIG_FILE", "default_config", "load_config", "parse_config"]

_NET_KEYS = {"premises", "rules", "consequent_signals", "consequent_scales", "order", "output_scale",
             "prior", "lower", "upper"}
_PREMISE_KEYS = {"signal", "centers", "widths", "exponents"}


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


def _network(name: str, spec: dict) -> Identified:
    if not isinstance(spec, dict):
        raise ConfigError(f"networks.{name}: must be a table")
    _unknown(f"networks.{name}", spec, _NET_KEYS)
    premises = []
    for j, p in enumerate(spec.get("premises", []), 1):
        if not isinstance(p, dict):
            raise ConfigError(f"networks.{name}.premises[{j}]: must be a table")
        _unknown(f"networks.{name}.premises[{j}]", p, _PREMISE_KEYS)
        missing = _PREMISE_KEYS - set(p)
        if missing:
            raise ConfigError(f"networks.{name}.premises[{j}]: missing {', '.join(sorted(missing))}")
        premises.append(MembershipSet(int(p["signal"]), tuple(map(float, p["centers"])),
                                      tuple(map(float, p["widths"])), tuple(map(float, p["exponents"]))))
    anfis = AnfisSpec(premises=tuple(premises), rules=spec.get("rules", "grid"),
                      consequent_signals=tuple(int(s) for s in spec.get("consequent_signals", ())),
                      consequent_scales=tuple(float(s) for s in spec.get("consequent_scales", ())),
                      order=int(spec.get("order", 1)), output_scale=float(spec.get("output_scale", 1.0)))
    return Identified(anfis, prior=float(spec.get("prior", 0.0)),
                      lower=float(spec.get("lower", -math.inf)), upper=float(spec.get("upper", math.inf)))


def parse_config(data: dict) -> ControllerConfig:
    """Build a :class:`ControllerConfig` from the parsed TOML tables."""
    _unknown("configuration", data, {"name", "structure", "networks", "parameters"})
    if "structure" not in data:
        raise ConfigError("configuration: missing [structure] (order m and the f, g lists)")
    st = data["structure"]
    _unknown("structure", st, {"m", "f", "g", "names", "as_printed"})
    m = st.get("m")
    check_count("structure.m", m, "m")
    nets = data.get("networks", {})
    used = set()
    funcs = {}
    for kind in ("f", "g"):
        entries = st.get(kind)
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
                out.append(_network(v, nets[v]))
            else:
                out.append(Known(float(v)))
        funcs[kind] = tuple(out)
    unused = sorted(set(nets) - used)
    if unused:
        raise ConfigError(f"networks: {', '.join(unused)} defined but not used by structure.f or structure.g")
    if not any(isinstance(fn, Identified) for fn in funcs["f"] + funcs["g"]):
        raise ConfigError("structure: nothing is identified (every f_i, g_i known): "
                          "this controller needs at least one identified function")
    structure = PlantStructure(m=m, f=funcs["f"], g=funcs["g"], names=tuple(st.get("names", ())),
                               as_printed=bool(st.get("as_printed", False)))
    params = dict(data.get("parameters", {}))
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
    return ControllerConfig(name=str(data.get("name", "custom")), structure=structure, **params)


DEFAULT_CONFIG_FILE = Path(__file__).resolve().parent.parent / "configs" / "flexible_joint.toml"


@functools.lru_cache(maxsize=1)
def default_config() -> ControllerConfig:
    """The configuration users get: ``fmu_src/configs/flexible_joint.toml`` (normal form, filter
    identification, commissioning).

    Read once per process and cached (the object is immutable): an FMU whose resources folder is
    removed after its first instance keeps working.
    """
    return load_config(DEFAULT_CONFIG_FILE)
