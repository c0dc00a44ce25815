"""modelDescription post-processing: what pythonfmu 0.7.0's ``to_xml`` leaves out, added so that
the file passes ``fmpy.validation.validate_fmu`` and ``fmutool -check``: UnitDefinitions,
per-variable unit, min, max and nominal, start values in shortest round-trip spelling, and the
ModelStructure with Outputs and InitialUnknowns and their dependencies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from xml.etree.ElementTree import Element, SubElement

from pythonfmu.enums import Fmi2Causality, Fmi2Initial
from pythonfmu.variables import Real

from .units import UNITS

__all__ = ["VarInfo", "complete"]


@dataclass(frozen=True)
class VarInfo:
    """What the modelDescription says of a variable beyond pythonfmu's attributes."""

    unit: str | None
    min: float | None
    max: float | None
    nominal: float | None
    output_depends: tuple[str, ...] | None
    initial_depends: tuple[str, ...] | None


def _fmt(value) -> str:
    """Shortest text that reads back to the same float, in xs:double spelling (INF, -INF, NaN)."""
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "INF" if value > 0 else "-INF"
    return repr(value)


def complete(root: Element, variables_in, info_of: dict[str, VarInfo],
             extra_units: dict[str, dict[str, int]]) -> Element:
    """Complete pythonfmu's modelDescription ``root`` of the slave whose variables are
    ``variables_in`` (in value-reference order), with ``info_of[name]`` for each registered one
    and the slave's own ``extra_units``; returns ``root``."""
    variables = list(variables_in)
    index = {v.name: i + 1 for i, v in enumerate(variables)}  # FMI 2.0: 1-based positions

    used = sorted({info.unit for info in info_of.values() if info.unit})
    units = Element("UnitDefinitions")
    for name in used:
        unit = SubElement(units, "Unit", name=name)
        exponents = UNITS.get(name, extra_units.get(name))
        if exponents:
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in exponents.items()})
    position = list(root).index(root.find("CoSimulation")) + 1
    if used:
        root.insert(position, units)

    for element, var in zip(root.find("ModelVariables"), variables):
        info = info_of.get(var.name)
        typed = element[0]
        if info is not None:
            if info.unit:
                typed.set("unit", info.unit)
            for key in ("min", "max", "nominal"):
                value = getattr(info, key)
                if value is not None:
                    typed.set(key, _fmt(value) if isinstance(var, Real) else str(int(value)))
        if isinstance(var, Real) and typed.get("start") is not None:
            typed.set("start", _fmt(var.start))

    structure = root.find("ModelStructure")
    for child in list(structure):
        structure.remove(child)

    def deps(names, owner):
        for n in names:
            if n not in index:
                raise ValueError(f"variable {owner}: dependency {n!r} is not a variable")
        return " ".join(str(i) for i in sorted(index[n] for n in names))

    outputs = [v for v in variables if v.causality == Fmi2Causality.output]
    if outputs:
        node = SubElement(structure, "Outputs")
        for v in outputs:
            SubElement(node, "Unknown", index=str(index[v.name]),
                       dependencies=deps(info_of[v.name].output_depends or (), v.name))
    initial_unknowns = [v for v in variables
                        if (v.causality == Fmi2Causality.output
                            and v.initial in (None, Fmi2Initial.calculated, Fmi2Initial.approx))
                        or v.causality == Fmi2Causality.calculatedParameter]
    if initial_unknowns:
        node = SubElement(structure, "InitialUnknowns")
        for v in initial_unknowns:
            attrib = {"index": str(index[v.name])}
            info = info_of.get(v.name)
            if info is not None and info.initial_depends is not None:
                attrib["dependencies"] = deps(info.initial_depends, v.name)
            SubElement(node, "Unknown", attrib)
    return root
