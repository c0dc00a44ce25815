"""The controller configuration as flat parameters (the FMU's variables) and back: one codec.

A configuration's flat parameters are declared once, by :func:`flat_parameters`, as a table
``{name: Flat}``: where each one lives in the :class:`~fmu_src.core.configs.ControllerConfig`
(a scalar field; a vector field and its position; an identified function's prior or bound; a
premise parameter of its network). :func:`encode` reads every entry, :func:`decode` writes the
entries named, so the names are never parsed back from text. Vectors are ``name[i]`` (1-based),
identified functions contribute ``f4.prior``, ``g4.lower``, ``f4.c[1,2]`` (premise input 1,
membership function 2) ...
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from .errors import ConfigError, check
from .structure import PlantStructure

__all__ = ["Flat", "flat_parameters", "encode", "decode", "VECTORS"]

# the per-step vector fields of ControllerConfig (one value per backstepping step; L per observer
# state): flat names name[1] .. name[n]
VECTORS = ("L", "c", "mu", "Gamma", "sigma", "g_U")
_NOT_FLAT = ("name", "structure", "vsc_steps", "vsc_weights", "x0")
_PREMISE_ATTRS = (("c", "centers"), ("a", "widths"), ("b", "exponents"))


@dataclass(frozen=True)
class Flat:
    """Where one flat parameter lives.

    kind : "scalar" (field ``field``), "vector" (``field[index]``), "bound" (``attr`` in
        ``prior``, ``lower``, ``upper`` of identified function ``field`` (``"f"``/``"g"``) of
        equation ``eq``) or "premise" (``attr`` in ``centers``, ``widths``, ``exponents`` of
        premise ``premise``, membership ``member``, of that function's network); indices 0-based.
    """

    kind: str
    field: str
    index: int = 0
    eq: int = 0
    attr: str = ""
    premise: int = 0
    member: int = 0


def flat_parameters(cfg) -> dict[str, Flat]:
    """``{flat name: Flat}`` of configuration ``cfg``, in the FMU's variable order."""
    table: dict[str, Flat] = {}
    for f in fields(cfg):
        if f.name in _NOT_FLAT:
            continue
        if f.name in VECTORS:
            for i in range(len(getattr(cfg, f.name))):
                table[f"{f.name}[{i + 1}]"] = Flat("vector", f.name, index=i)
        else:
            table[f.name] = Flat("scalar", f.name)
    for kind, i in cfg.structure.identified():
        fn = getattr(cfg.structure, kind)[i - 1]
        key = f"{kind}{i}"
        table[f"{key}.prior"] = Flat("bound", kind, eq=i, attr="prior")
        for bound in ("lower", "upper"):
            if math.isfinite(getattr(fn, bound)):
                table[f"{key}.{bound}"] = Flat("bound", kind, eq=i, attr=bound)
        for l, ms in enumerate(fn.anfis.premises):
            for j in range(ms.size):
                for short, attr in _PREMISE_ATTRS:
                    table[f"{key}.{short}[{l + 1},{j + 1}]"] = Flat(
                        "premise", kind, eq=i, attr=attr, premise=l, member=j)
    return table


def _read(cfg, p: Flat):
    if p.kind == "scalar":
        return getattr(cfg, p.field)
    if p.kind == "vector":
        return float(getattr(cfg, p.field)[p.index])
    fn = getattr(cfg.structure, p.field)[p.eq - 1]
    if p.kind == "bound":
        return getattr(fn, p.attr)
    return getattr(fn.anfis.premises[p.premise], p.attr)[p.member]


def encode(cfg) -> dict:
    """Flat ``{name: value}`` of every scalar design parameter of ``cfg`` (FMU variable names)."""
    return {name: _read(cfg, p) for name, p in flat_parameters(cfg).items()}


def decode(cfg, values: dict):
    """A validated copy of ``cfg`` with the flat parameters ``values`` changed; unknown names are
    refused (ConfigError naming the parameter, the value and the rule)."""
    if not values:
        return cfg
    table = flat_parameters(cfg)
    for name in values:
        if name not in table:
            raise ConfigError(f"{name}: unknown controller parameter "
                              f"(known: {', '.join(sorted(table)[:12])}, ...)")
    top, vec, struct = {}, {}, {}
    for name, v in values.items():
        p = table[name]
        if p.kind == "scalar":
            top[name] = _coerce(name, v, type(getattr(cfg, p.field)))
        elif p.kind == "vector":
            vec.setdefault(p.field, {})[p.index] = v
        else:
            struct[name] = (p, v)
    for vname, entries in vec.items():
        cur = list(getattr(cfg, vname))
        for i, v in entries.items():
            cur[i] = _coerce(f"{vname}[{i + 1}]", v, float)
        top[vname] = tuple(cur)
    structure = cfg.structure
    if struct:
        structure = _structure_with(structure, struct)
    try:
        return replace(cfg, structure=structure, **top)
    except TypeError as exc:
        raise ConfigError(str(exc)) from None


def _coerce(name, v, typ):
    if typ is bool:
        if isinstance(v, str):
            check(v.lower() in ("true", "false", "1", "0"), name, v, "must be a boolean")
            return v.lower() in ("true", "1")
        return bool(v)
    if typ is int:
        check(float(v) == int(float(v)), name, v, "must be an integer")
        return int(float(v))
    if typ is float:
        try:
            return float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"{name}={v!r}: must be a real number") from None
    return v


def _structure_with(structure: PlantStructure, values: dict) -> PlantStructure:
    """``structure`` with the identified functions' flat parameters ``{name: (Flat, value)}``."""
    f, g = list(structure.f), list(structure.g)
    together: dict[tuple[str, int], dict] = {}     # prior and bounds of one function change at once
    for name, (p, v) in values.items():
        if p.kind == "bound":
            together.setdefault((p.field, p.eq), {})[p.attr] = (name, _coerce(name, v, float))
    for (kind, i), changes in together.items():
        funcs = f if kind == "f" else g
        try:
            funcs[i - 1] = replace(funcs[i - 1], **{k: val for k, (_, val) in changes.items()})
        except ConfigError as exc:
            names = ", ".join(f"{n}={val!r}" for n, val in changes.values())
            raise ConfigError(f"{names}: {str(exc).split(': ', 1)[-1]}") from None
    for name, (p, v) in values.items():
        if p.kind != "premise":
            continue
        funcs = f if p.field == "f" else g
        fn = funcs[p.eq - 1]
        v = _coerce(name, v, float)
        try:
            prem = list(fn.anfis.premises)
            vals = list(getattr(prem[p.premise], p.attr))
            vals[p.member] = v
            prem[p.premise] = replace(prem[p.premise], **{p.attr: tuple(vals)})
            funcs[p.eq - 1] = replace(fn, anfis=replace(fn.anfis, premises=tuple(prem)))
        except ConfigError as exc:
            rule = str(exc).split(": ", 1)[-1]
            raise ConfigError(f"{name}={v!r}: {rule}") from None
    try:
        return replace(structure, f=tuple(f), g=tuple(g))
    except ConfigError as exc:
        names = ", ".join(sorted(values))
        raise ConfigError(f"{exc} (after setting {names})") from None
