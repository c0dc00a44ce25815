"""The closed loop packaged for other tools: an SSP 1.0 archive and one container FMU.

Both are written from a scenario (default ``paper-payload``) bound to the two project FMUs, so
that they hold the scenario's connections, start values and time grid:

* :func:`build_ssp` writes ``ClosedLoop.ssp``: ``SystemStructure.ssd`` (SSP 1.0) with the two
  components (``resources/<model>.fmu``), their connectors with types and units, the scenario's
  connections, its start values as inline parameter bindings (``ssv:ParameterSet``), and a
  ``DefaultExperiment`` (start, stop) whose OSP annotation (``osp:FixedStepAlgorithm``,
  ``baseStepSize``) gives libcosim its communication step. An SSP has no timed events: the
  scenario's events are not in it (apply them with the importing tool, e.g. libcosim's override
  manipulator; see docs/other-tools.md).
* :func:`build_container` writes ``ClosedLoop.fmu`` with fmu-manipulation-toolbox's
  ``FMUContainer``: one FMI 2.0 co-simulation FMU that embeds both FMUs, links them internally and
  exposes ``y``, ``y_d``, ``u``, ``t_sample`` (outputs) and ``m_p`` (tunable parameter). Its
  internal step is the scenario's step, its DefaultExperiment the scenario's start and stop time.
  ``algorithm="gauss-seidel"`` builds it in the toolbox's *sequential* mode, the FMUs stepping in
  the scenario's order (controller, then plant), each with the outputs just computed by the
  previous one, as :mod:`cosim.engine.fmpy_engine`'s Gauss-Seidel; ``"jacobi"`` in its default *parallel*
  mode (every FMU steps from the outputs of the previous communication point), as the Jacobi
  master and libcosim.

The container forwards ``fmi2Get``/``fmi2Set`` of an exposed variable directly to the embedded FMU,
so its outputs at communication point ``t`` are the embedded FMUs' outputs after their steps to
``t``: ``y(t)`` of the plant, but ``u`` and ``y_d`` of the controller's sample at ``t - h``
(the controller computes them in its step from ``t - h``; ``t_sample`` is that sample's time).
"""
from __future__ import annotations

import json
import logging
import shutil
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from .scenarios.binding import Plan, bind
from .scenarios.schema import FmuSpec, ScenarioError, load_scenario

__all__ = ["SSP_NAME", "CONTAINER_NAME", "CONTAINER_PORTS", "closed_loop_plan", "build_ssp",
           "build_container", "ssd_text"]

SSP_NAME = "ClosedLoop.ssp"
CONTAINER_NAME = "ClosedLoop.fmu"

NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    # OSP's SSP annotations, read by libcosim (osp:FixedStepAlgorithm, osp:StepSizeHint)
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
}
_OSP_TYPE = "com.opensimulationplatform"

# container port -> (instance, variable); the inputs of the container are parameters it forwards
CONTAINER_PORTS: dict[str, dict[str, tuple[str, str]]] = {
    "outputs": {"y": ("plant", "y"), "y_d": ("controller", "y_d"), "u": ("controller", "u"),
                "t_sample": ("controller", "t")},
    "parameters": {"m_p": ("plant", "m_p")},
}

log = logging.getLogger(__name__)


def closed_loop_plan(fmus: dict[str, Path], scenario: str | Path = "paper-payload",
                     algorithm: str | None = None) -> Plan:
    """The scenario bound to the FMU files ``fmus`` (``{instance: path}``), not to its own paths."""
    sc = load_scenario(scenario)
    missing = [f.name for f in sc.fmus if f.name not in fmus]
    if missing:
        raise ScenarioError(f"{sc.name}: no FMU given for instance(s) {', '.join(missing)}")
    sc = replace(sc, fmus=tuple(FmuSpec(f.name, Path(fmus[f.name])) for f in sc.fmus))
    return bind(sc, algorithm)


def _q(prefix: str, tag: str) -> str:
    return f"{{{NS[prefix]}}}{tag}"


def _sub(parent: ET.Element, prefix: str, tag: str, **attrs: Any) -> ET.Element:
    return ET.SubElement(parent, _q(prefix, tag),
                         {k: _xml_value(v) for k, v in attrs.items() if v is not None})


def _xml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


_SSC_TYPE = {"Real": "Real", "Integer": "Integer", "Boolean": "Boolean", "String": "String"}
_KIND = {"input": "input", "output": "output", "parameter": "parameter",
         "calculatedParameter": "calculatedParameter"}


def ssd_text(plan: Plan) -> str:
    """``SystemStructure.ssd`` (SSP 1.0) of ``plan``; components refer to ``resources/<file>``.

    Connectors: every input and output of each FMU, and the parameters given start values.
    libcosim reads the prefixes literally (``ssd:``, ``ssc:``, ``ssv:``, ``osp:``), so they are
    the conventional ones.
    """
    for prefix, uri in NS.items():
        ET.register_namespace(prefix, uri)
    sc = plan.scenario
    root = ET.Element(_q("ssd", "SystemStructureDescription"),
                      {"version": "1.0", "name": "ClosedLoop"})
    events = "; ".join(f"{e.target[0]}.{e.target[1]} = {e.value!r} at {e.time!r} s"
                       for e in sc.events)
    description = (f"{sc.description}. Built from scenario {sc.name}."
                   + (f" Not in this SSP (it has no timed events): {events}." if events else ""))
    system = _sub(root, "ssd", "System", name="ClosedLoop", description=description)
    elements = _sub(system, "ssd", "Elements")
    start_by_instance: dict[str, list[tuple[Any, Any]]] = {}
    for r, value in plan.start:
        start_by_instance.setdefault(r.instance, []).append((r, value))
    units: dict[str, Any] = {}
    for inst in plan.instances:
        model = plan.models[inst]
        md = model.md
        comp = _sub(elements, "ssd", "Component", name=inst,
                    type="application/x-fmu-sharedlibrary", source=f"resources/{model.path.name}",
                    implementation="CoSimulation")
        connectors = _sub(comp, "ssd", "Connectors")
        bound = {r.name for r, _ in start_by_instance.get(inst, [])}
        unit_defs = {u.name: u for u in md.unitDefinitions}
        for v in md.modelVariables:
            if not (v.causality in ("input", "output") or v.name in bound):
                continue
            if v.type not in _SSC_TYPE:
                raise ScenarioError(f"{inst}.{v.name}: type {v.type} has no SSP connector type")
            kind = _KIND.get(v.causality)
            if kind is None:
                raise ScenarioError(f"{inst}.{v.name}: causality {v.causality} cannot be bound")
            con = _sub(connectors, "ssd", "Connector", name=v.name, kind=kind,
                       description=v.description or None)
            unit = v.unit if v.type == "Real" and v.unit in unit_defs else None
            _sub(con, "ssc", _SSC_TYPE[v.type], unit=unit)
            if unit:
                units[unit] = unit_defs[unit]
        if inst in start_by_instance:
            bindings = _sub(comp, "ssd", "ParameterBindings")
            binding = _sub(bindings, "ssd", "ParameterBinding")
            values = _sub(binding, "ssd", "ParameterValues")
            pset = _sub(values, "ssv", "ParameterSet", version="1.0", name=f"{inst}-start")
            params = _sub(pset, "ssv", "Parameters")
            for r, value in start_by_instance[inst]:
                p = _sub(params, "ssv", "Parameter", name=r.name)
                kind = {"Real": "Real", "Integer": "Integer", "Enumeration": "Integer",
                        "Boolean": "Boolean", "String": "String"}[r.type]
                _sub(p, "ssv", kind, value=float(value) if kind == "Real" else value)
        annotations = _sub(comp, "ssd", "Annotations")
        ann = _sub(annotations, "ssc", "Annotation", type=_OSP_TYPE)
        _sub(ann, "osp", "StepSizeHint", value=float(sc.step))
    connections = _sub(system, "ssd", "Connections")
    for a, b in plan.connections:
        _sub(connections, "ssd", "Connection", startElement=a.instance, startConnector=a.name,
             endElement=b.instance, endConnector=b.name)
    if units:
        units_el = _sub(root, "ssd", "Units")
        for name in sorted(units):
            bu = units[name].baseUnit
            unit_el = _sub(units_el, "ssc", "Unit", name=name)
            exps = {k: getattr(bu, k, 0) for k in ("kg", "m", "s", "A", "K", "mol", "cd", "rad")}
            attrs = {k: int(e) for k, e in exps.items() if e}
            if bu is not None and float(bu.factor) != 1.0:
                attrs["factor"] = float(bu.factor)
            if bu is not None and float(bu.offset) != 0.0:
                attrs["offset"] = float(bu.offset)
            _sub(unit_el, "ssc", "BaseUnit", **attrs)
    experiment = _sub(root, "ssd", "DefaultExperiment", startTime=float(sc.start_time),
                      stopTime=float(sc.stop_time))
    annotations = _sub(experiment, "ssd", "Annotations")
    ann = _sub(annotations, "ssc", "Annotation", type=_OSP_TYPE)
    algorithm = _sub(ann, "osp", "Algorithm")
    _sub(algorithm, "osp", "FixedStepAlgorithm", baseStepSize=float(sc.step))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode", xml_declaration=False) + "\n"


def _atomic_target(out_dir: Path, name: str) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir / name, out_dir / f".{name}.part"


def build_ssp(out_dir: str | Path, fmus: dict[str, Path],
              scenario: str | Path = "paper-payload") -> Path:
    """Write ``out_dir/ClosedLoop.ssp`` (SSP 1.0) for ``scenario`` with the FMU files ``fmus``."""
    plan = closed_loop_plan(fmus, scenario)
    target, part = _atomic_target(Path(out_dir), SSP_NAME)
    text = '<?xml version="1.0" encoding="UTF-8"?>\n' + ssd_text(plan)
    try:
        with zipfile.ZipFile(part, "w") as zf:
            zf.writestr(zipfile.ZipInfo("SystemStructure.ssd", date_time=(2020, 1, 1, 0, 0, 0)),
                        text.encode("utf-8"), compress_type=zipfile.ZIP_DEFLATED)
            for inst in plan.instances:  # FMUs are zip archives already: stored as they are
                path = plan.models[inst].path
                zf.write(path, f"resources/{path.name}", compress_type=zipfile.ZIP_STORED)
        part.replace(target)
    finally:
        part.unlink(missing_ok=True)
    return target


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def _container_description(plan: Plan, files: dict[str, str], sequential: bool) -> dict:
    """The wiring in fmu-manipulation-toolbox's JSON format (``fmucontainer -container X.json``
    rebuilds the same wiring; the start/stop time then come from the first FMU)."""
    return {
        "name": CONTAINER_NAME,
        "step_size": plan.scenario.step,
        "mt": False, "profiling": False, "sequential": sequential,
        "auto_link": False, "auto_input": False, "auto_output": False,
        "auto_parameter": False, "auto_local": False,
        "fmu": [files[inst] for inst in plan.order],
        "link": [[files[a.instance], a.name, files[b.instance], b.name]
                 for a, b in plan.connections],
        "output": [[files[i], v, name] for name, (i, v) in CONTAINER_PORTS["outputs"].items()],
        "input": [[name, files[i], v] for name, (i, v) in CONTAINER_PORTS["parameters"].items()],
        "start": [[files[r.instance], r.name, _xml_value(v)] for r, v in plan.start],
    }


def build_container(out_dir: str | Path, fmus: dict[str, Path],
                    scenario: str | Path = "paper-payload",
                    algorithm: str = "gauss-seidel", name: str = CONTAINER_NAME) -> Path:
    """Write ``out_dir/<name>`` (default ``ClosedLoop.fmu``), the closed loop as one container FMU.

    ``algorithm``: ``"gauss-seidel"`` (toolbox's sequential mode, the scenario's order) or
    ``"jacobi"`` (its parallel mode). Ports: :data:`CONTAINER_PORTS`. The toolbox's log goes to
    this module's logger at DEBUG level; an error it reports other than an embedded input left
    unconnected (the controller's ``y_ref``, unused with its internal reference) fails the build.
    """
    from fmu_manipulation_toolbox.container import FMUContainer, FMUContainerError

    if algorithm not in ("gauss-seidel", "jacobi"):
        raise ValueError(f"algorithm must be 'gauss-seidel' or 'jacobi', not {algorithm!r}")
    plan = closed_loop_plan(fmus, scenario, algorithm)
    sequential = algorithm == "gauss-seidel"
    sc = plan.scenario
    identifier = Path(name).stem
    out_dir = Path(out_dir)
    target, part = _atomic_target(out_dir, name)
    files = {inst: plan.models[inst].path.name for inst in plan.order}
    if len(set(files.values())) != len(files):
        raise ScenarioError("the container embeds each FMU file once; two instances share a file")
    toolbox_log = logging.getLogger("fmu_manipulation_toolbox")
    capture = _Capture()
    saved = (toolbox_log.level, toolbox_log.propagate)
    toolbox_log.addHandler(capture)
    toolbox_log.setLevel(logging.INFO)
    toolbox_log.propagate = False
    try:
        with tempfile.TemporaryDirectory(prefix="nfbc_container_") as tmp:
            work = Path(tmp)
            for inst in plan.order:
                shutil.copy2(plan.models[inst].path, work / files[inst])
            description = work / f"{identifier}.json"
            description.write_text(json.dumps(_container_description(plan, files, sequential),
                                              indent=2) + "\n", encoding="utf-8")
            try:
                c = FMUContainer(identifier, work, description_pathname=description, fmi_version=2)
                for inst in plan.order:  # the order of the sequential mode
                    c.get_fmu(files[inst])
                for a, b in plan.connections:
                    c.add_link(files[a.instance], a.name, files[b.instance], b.name)
                for port, (inst, var) in CONTAINER_PORTS["outputs"].items():
                    c.add_output(files[inst], var, port)
                for port, (inst, var) in CONTAINER_PORTS["parameters"].items():
                    c.add_input(port, files[inst], var)
                for r, value in plan.start:
                    c.add_start_value(files[r.instance], r.name, _xml_value(value))
                c.start_time = float(sc.start_time)
                c.stop_time = float(sc.stop_time)
                c.make_fmu(f"{identifier}.fmu", step_size=float(sc.step), sequential=sequential)
            except FMUContainerError as exc:
                raise RuntimeError(f"fmu-manipulation-toolbox: {exc}") from exc
            bad = [r.getMessage() for r in capture.records if r.levelno >= logging.ERROR
                   and not r.getMessage().endswith("is not connected")]
            if bad:
                raise RuntimeError(f"fmu-manipulation-toolbox: {bad[0]}")
            shutil.move(str(work / f"{identifier}.fmu"), part)
        part.replace(target)
    finally:
        part.unlink(missing_ok=True)
        toolbox_log.removeHandler(capture)
        toolbox_log.setLevel(saved[0])
        toolbox_log.propagate = saved[1]
        for r in capture.records:
            log.debug("fmu-manipulation-toolbox: %s: %s", r.levelname, r.getMessage())
    return target
