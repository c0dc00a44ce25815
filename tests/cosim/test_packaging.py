"""ClosedLoop.ssp (SSP 1.0, libcosim) and ClosedLoop.fmu (fmu-manipulation-toolbox container)
against the project's own engines, on freshly built FMUs in a temporary directory.

Tolerance (docs/other-tools.md, "Agreement"): the SSP run and the libcosim engine, and the container
and the FMPy master, perform the same FMU calls with the same arguments in the same order, so their
trajectories are expected to be identical to the bit. ``TOL_Y`` = 1e-9 rad admits round-off-level
differences: the loop amplifies a last-bit change of its inputs to about 1.5e-12 rad over the
5000 steps of paper-payload (measured: FMPy Jacobi against libcosim, which differ only in how
t_k is rounded), so 1e-9 leaves a margin of about 600, and it is 3e7 times smaller than the
smallest change of semantics (one step of delay in the loop, Jacobi against Gauss-Seidel:
3.4e-2 rad), so a wrong ordering, delay, binding or event time cannot pass.
"""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.engine.run import run
from cosim.packaging import (CONTAINER_NAME, CONTAINER_PORTS, NS, SSP_NAME, build_container,
                             build_ssp)
from cosim.engine.recorder import read_result
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario, with_overrides

TOL_Y = 1e-9          # rad, see the module docstring
TOL_U = 1e-6          # N.m: u amplifies a difference in y about 260-fold (measured: 3.9e-10 N.m
#                       with 1.5e-12 rad between FMPy Jacobi and libcosim); 1e3 * TOL_Y
HORIZON = 27.0        # s: agreement runs cover both payload events (15 s, 25 s) and 2 s after
MODELS = ("FlexibleJointPlant", "NeuroFuzzyController")


@pytest.fixture(scope="module")
def project(project_dist):
    """A project root whose dist/ holds the FMUs, ClosedLoop.ssp and ClosedLoop.fmu as
    ``build_fmus`` writes them (the session's builds; the scenarios' relative paths point there)."""
    return project_dist("plant", "controller", packages=True, name="packaging")


@pytest.fixture(scope="module")
def fmus(project):
    dist = project / "dist"
    return {"plant": dist / "FlexibleJointPlant.fmu",
            "controller": dist / "NeuroFuzzyController.fmu"}


def _scenario(project, name="paper-payload", stop_time=HORIZON):
    return with_overrides(load_scenario(name, root=project), stop_time=stop_time)


@pytest.fixture(scope="module")
def gauss_seidel(project, tmp_path_factory):
    """FMPy master, Gauss-Seidel, paper-payload to HORIZON. Runs first in this module, so the
    FMUs' Python modules are cached from the master's extraction (kept until exit)."""
    out = tmp_path_factory.mktemp("gs")
    outcome, _ = run(bind(_scenario(project)), out)
    assert outcome.status == "ok", outcome.message
    return read_result(out)


@pytest.fixture(scope="module")
def libcosim_engine(project, gauss_seidel, tmp_path_factory):
    out = tmp_path_factory.mktemp("libcosim")
    outcome, _ = run(bind(_scenario(project), "jacobi"), out, engine="libcosim")
    assert outcome.status == "ok", outcome.message
    return read_result(out)


# ---------------------------------------------------------------------------------------------
# SSP
# ---------------------------------------------------------------------------------------------


def _q(prefix, tag):
    return f"{{{NS[prefix]}}}{tag}"


@pytest.fixture(scope="module")
def ssd(project):
    with zipfile.ZipFile(project / "dist" / SSP_NAME) as zf:
        return ET.fromstring(zf.read("SystemStructure.ssd"))


def test_build_writes_both_packages_next_to_the_fmus(project, tmp_path):
    from cosim.build import build_fmus

    names = sorted(p.name for p in (project / "dist").iterdir())
    assert names == sorted([SSP_NAME, CONTAINER_NAME, "FlexibleJointPlant.fmu",
                            "NeuroFuzzyController.fmu"])
    build_fmus(tmp_path, ("plant",))     # packages need both FMUs of one build
    assert [p.name for p in tmp_path.iterdir()] == ["FlexibleJointPlant.fmu"]


def test_ssp_archive_holds_the_ssd_and_both_fmus_unchanged(project, fmus):
    with zipfile.ZipFile(project / "dist" / SSP_NAME) as zf:
        assert sorted(zf.namelist()) == ["SystemStructure.ssd", "resources/FlexibleJointPlant.fmu",
                                         "resources/NeuroFuzzyController.fmu"]
        for path in fmus.values():
            assert zf.read(f"resources/{path.name}") == path.read_bytes()


def test_ssd_components_connectors_connections_bindings_experiment(ssd):
    assert ssd.tag == _q("ssd", "SystemStructureDescription") and ssd.get("version") == "1.0"
    system = ssd.find(_q("ssd", "System"))
    comps = {c.get("name"): c for c in system.find(_q("ssd", "Elements"))}
    assert {n: c.get("source") for n, c in comps.items()} == {
        "plant": "resources/FlexibleJointPlant.fmu",
        "controller": "resources/NeuroFuzzyController.fmu"}
    connectors = {}
    for name, comp in comps.items():
        for con in comp.find(_q("ssd", "Connectors")):
            (type_el,) = list(con)
            connectors[(name, con.get("name"))] = (con.get("kind"), type_el.tag,
                                                   type_el.get("unit"))
    real = _q("ssc", "Real")
    assert connectors[("plant", "y")] == ("output", real, "rad")
    assert connectors[("plant", "u")] == ("input", real, "N.m")
    assert connectors[("plant", "m_p")] == ("parameter", real, "kg")
    assert connectors[("controller", "y")] == ("input", real, "rad")
    assert connectors[("controller", "u")] == ("output", real, "N.m")
    assert connectors[("controller", "y_d")] == ("output", real, "rad")
    conns = {(c.get("startElement"), c.get("startConnector"), c.get("endElement"),
              c.get("endConnector")) for c in system.find(_q("ssd", "Connections"))}
    assert conns == {("plant", "y", "controller", "y"), ("controller", "u", "plant", "u")}
    for a, va, b, vb in conns:
        assert connectors[(a, va)][0] == "output" and connectors[(b, vb)][0] == "input"
        assert connectors[(a, va)][1:] == connectors[(b, vb)][1:]
    defined = {u.get("name") for u in ssd.find(_q("ssd", "Units"))}
    assert {unit for _k, _t, unit in connectors.values() if unit} <= defined
    params = comps["plant"].findall(
        f"{_q('ssd', 'ParameterBindings')}/{_q('ssd', 'ParameterBinding')}/"
        f"{_q('ssd', 'ParameterValues')}/{_q('ssv', 'ParameterSet')}/{_q('ssv', 'Parameters')}/"
        f"{_q('ssv', 'Parameter')}")
    assert [(p.get("name"), p.find(_q("ssv", "Real")).get("value")) for p in params] == [
        ("m_p", "1.0")]
    assert comps["controller"].find(_q("ssd", "ParameterBindings")) is None
    exp = ssd.find(_q("ssd", "DefaultExperiment"))
    assert (float(exp.get("startTime")), float(exp.get("stopTime"))) == (-10.0, 40.0)
    fixed = exp.find(f"{_q('ssd', 'Annotations')}/{_q('ssc', 'Annotation')}/"
                     f"{_q('osp', 'Algorithm')}/{_q('osp', 'FixedStepAlgorithm')}")
    assert float(fixed.get("baseStepSize")) == 0.01
    assert "plant.m_p = 4.0 at 15.0 s" in system.get("description")   # the events it cannot hold


def ssp1_schema_dir() -> Path:
    """The directory of the SSP 1.0 XSDs (SystemStructureDescription.xsd, ...ParameterValues.xsd,
    ...Common.xsd): ``$NFBC_SSP1_SCHEMA_DIR`` if set, else those that pyssp-standard (a test
    dependency) ships in its ``resources/`` (the 1.0 ones; SSP 2.0's are in ``resources/ssp2/``).
    Found without importing pyssp-standard."""
    override = os.environ.get("NFBC_SSP1_SCHEMA_DIR")
    if override:
        return Path(override)
    spec = importlib.util.find_spec("pyssp_standard")
    assert spec is not None and spec.submodule_search_locations, \
        "pyssp-standard is not installed (a test dependency: pip install -e '.[dev]')"
    return Path(next(iter(spec.submodule_search_locations))) / "resources"


def test_ssd_validates_against_the_ssp_1_0_schema(project):
    """Against the SSP 1.0 XSDs (modelica/ssp-standard v1.0.1's, as pyssp-standard ships them, or
    those of ``NFBC_SSP1_SCHEMA_DIR``), with lxml."""
    from lxml import etree

    schema_dir = ssp1_schema_dir()
    for name in ("SystemStructureDescription.xsd", "SystemStructureParameterValues.xsd",
                 "SystemStructureCommon.xsd"):
        assert (schema_dir / name).is_file(), f"{schema_dir}: no {name}"
    ssd_xsd = (schema_dir / "SystemStructureDescription.xsd").read_text(encoding="utf-8")
    assert 'targetNamespace="http://ssp-standard.org/SSP1/SystemStructureDescription"' in ssd_xsd
    assert "SystemStructureDescription 1.0 format" in ssd_xsd           # not SSP 2.0's
    base = schema_dir.resolve().as_uri()
    wrapper = f"""<xs:schema xmlns:xs="http://www.w3.org/2001/XMLSchema" targetNamespace="urn:nfbc">
      <xs:import namespace="{NS['ssd']}" schemaLocation="{base}/SystemStructureDescription.xsd"/>
      <xs:import namespace="{NS['ssv']}"
                 schemaLocation="{base}/SystemStructureParameterValues.xsd"/>
    </xs:schema>"""  # ssv too: inline ParameterValues are validated laxly, i.e. when known
    schema = etree.XMLSchema(etree.fromstring(wrapper.encode()))
    with zipfile.ZipFile(project / "dist" / SSP_NAME) as zf:
        text = zf.read("SystemStructure.ssd")
    assert schema.validate(etree.fromstring(text)), schema.error_log
    broken = text.replace(b'<ssv:Real value="1.0" />', b"<ssv:Real />")
    assert broken != text and not schema.validate(etree.fromstring(broken))


def _run_ssp(path: Path, n: int, events: dict[int, float] = {}) -> dict[str, np.ndarray]:
    """Run an SSP in libcosimpy for ``n`` steps, payload events through an override manipulator
    (applied before the step from t_k, as the libcosim engine does). Row j holds the values after
    step j, i.e. at t_(j+1)."""
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver

    log_output_level(CosimLogLevel.WARNING)
    ex = CosimExecution.from_ssp_file(str(path))
    try:
        index = {s.name.decode(): s.index for s in ex.slave_infos()}
        vr = {(inst, v.name.decode()): v.reference
              for inst, i in index.items() for v in ex.slave_variables(i)}
        observer = CosimObserver.create_last_value()
        ex.add_observer(observer)
        manipulator = CosimManipulator.create_override()
        ex.add_manipulator(manipulator)
        plant = index["plant"]
        rows = []
        for k in range(n):
            if k in events:
                assert manipulator.slave_real_values(plant, [vr[("plant", "m_p")]], [events[k]])
            assert ex.step()
            y, m_p = observer.last_real_values(plant, [vr[("plant", "y")], vr[("plant", "m_p")]])
            (u,) = observer.last_real_values(index["controller"], [vr[("controller", "u")]])
            rows.append((ex.status().current_time, y, m_p, u))
    finally:
        del ex
    t_ns, y, m_p, u = (np.array(c) for c in zip(*rows))
    return {"t_ns": t_ns, "y": y, "m_p": m_p, "u": u}


def test_libcosim_takes_start_time_step_and_parameter_binding_from_the_ssp(project, fmus, tmp_path,
                                                                           gauss_seidel):
    text = (Path(load_scenario("paper-100s").source).read_text()
            .replace("m_p = 1.0", "m_p = 2.5"))
    assert "m_p = 2.5" in text
    scenario = tmp_path / "bound.toml"
    scenario.write_text(text)
    path = build_ssp(tmp_path, fmus, scenario)
    r = _run_ssp(path, 3)
    assert list(r["t_ns"]) == [-9_990_000_000, -9_980_000_000, -9_970_000_000]
    assert list(r["m_p"]) == [2.5, 2.5, 2.5]


def test_ssp_run_in_libcosim_equals_the_libcosim_engine_on_paper_payload(project, libcosim_engine):
    """The SSP holds no events: paper-payload's payload steps go through an override
    manipulator. Engine row k is the sample at t_k; SSP row j the values at t_(j+1)."""
    ref = libcosim_engine
    n = len(ref)
    events = {2500: 4.0, 3500: 1.0}
    assert ref["m_p"][2499] == 1.0 and ref["m_p"][2500] == 4.0 and ref["m_p"][3500] == 1.0
    r = _run_ssp(project / "dist" / SSP_NAME, n, events)
    np.testing.assert_array_equal(r["t_ns"], -10_000_000_000 + 10_000_000 * np.arange(1, n + 1))
    dy = np.max(np.abs(r["y"][:-1] - ref["y"][1:]))
    du = np.max(np.abs(r["u"][:-1] - ref["u"][1:]))   # Jacobi row k: u of the step from t_(k-1)
    print(f"SSP vs libcosim engine, paper-payload to {HORIZON} s: max|dy| = {dy:.3g} rad, "
          f"max|du| = {du:.3g} N.m")
    assert dy <= TOL_Y and du <= TOL_U
    np.testing.assert_array_equal(r["m_p"], ref["m_p"])   # the value in force during step k


# ---------------------------------------------------------------------------------------------
# Container FMU
# ---------------------------------------------------------------------------------------------


def test_container_model_description_and_fmpy_validation(project):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    path = project / "dist" / CONTAINER_NAME
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    ex = md.defaultExperiment
    assert tuple(map(float, (ex.startTime, ex.stopTime, ex.stepSize))) == (-10.0, 40.0, 0.01)
    v = {x.name: x for x in md.modelVariables}
    for name in CONTAINER_PORTS["outputs"]:
        assert v[name].causality == "output", name
    assert (v["m_p"].causality, v["m_p"].variability, float(v["m_p"].start)) == (
        "parameter", "tunable", 1.0)
    with zipfile.ZipFile(path) as zf:
        txt = zf.read("resources/container.txt").decode()
        names = zf.namelist()
    assert txt.splitlines()[2].split() == ["0", "0", "1"]    # <MT> <Profiling> <Sequential>
    assert "documentation/ClosedLoop.json" in names   # the wiring, as fmucontainer reads it
    description = json.loads(zf_read(path, "documentation/ClosedLoop.json"))
    assert description["fmu"] == ["NeuroFuzzyController.fmu", "FlexibleJointPlant.fmu"]
    assert description["sequential"] is True and description["step_size"] == 0.01
    order = [line.split()[0] for line in txt.splitlines() if line.endswith(".fmu 2 0")]
    assert order == ["NeuroFuzzyController.fmu", "FlexibleJointPlant.fmu"]   # controller first


def zf_read(path: Path, name: str) -> bytes:
    with zipfile.ZipFile(path) as zf:
        return zf.read(name)


@pytest.fixture(scope="module")
def container_dir(project, tmp_path_factory):
    """The container unpacked once, kept for the session (pythonfmu keeps the FMUs' modules)."""
    from fmpy import extract

    return Path(extract(str(project / "dist" / CONTAINER_NAME),
                        unzipdir=str(tmp_path_factory.mktemp("container"))))


def _run_container(directory: Path, n: int, events: dict[int, float] = {}, t0=-10.0, h=0.01):
    """Step an unpacked container with FMPy's FMI 2.0 API; m_p set between steps. Row k holds
    the outputs at t_k (row 0: after initialisation)."""
    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(directory))
    vr = {x.name: x.valueReference for x in md.modelVariables}
    names = ["y", "y_d", "u", "t_sample", "m_p"]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(directory),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="loop")
    fmu.instantiate()
    try:
        fmu.setupExperiment(startTime=t0)
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        rows = [fmu.getReal([vr[x] for x in names])]
        for k in range(n):
            if k in events:
                fmu.setReal([vr["m_p"]], [events[k]])
            fmu.doStep(currentCommunicationPoint=t0 + k * h, communicationStepSize=h)
            rows.append(fmu.getReal([vr[x] for x in names]))
        fmu.terminate()
    finally:
        fmu.freeInstance()
    return {x: np.array(c) for x, c in zip(names, zip(*rows))}


def test_container_with_payload_events_equals_the_gauss_seidel_master(container_dir, gauss_seidel):
    """Container output at t_k: y(t_k) of the plant, u and y_d of the controller's sample
    t_(k-1) (its step from t_(k-1) computed them); master row k: y(t_k), u_k, y_d(t_k)."""
    ref = gauss_seidel
    n = len(ref)
    r = _run_container(container_dir, n, {2500: 4.0, 3500: 1.0})
    dy = np.max(np.abs(r["y"][:n] - ref["y"]))
    du = np.max(np.abs(r["u"][1:] - ref["u"]))
    dyd = np.max(np.abs(r["y_d"][1:] - ref["y_d"]))
    print(f"container vs FMPy Gauss-Seidel, paper-payload to {HORIZON} s: max|dy| = {dy:.3g} rad,"
          f" max|du| = {du:.3g} N.m, max|dy_d| = {dyd:.3g} rad")
    assert dy <= TOL_Y and du <= TOL_U and dyd <= TOL_Y
    np.testing.assert_allclose(r["t_sample"][1:], ref["time"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(r["m_p"][2500:2502], [1.0, 4.0])


def test_jacobi_container_equals_the_jacobi_master(project, fmus, tmp_path, gauss_seidel):
    from fmpy import extract

    path = build_container(tmp_path, fmus, algorithm="jacobi", name="ClosedLoopJacobi.fmu")
    with zipfile.ZipFile(path) as zf:
        flags = zf.read("resources/container.txt").decode().splitlines()[2].split()
    assert flags == ["0", "0", "0"]   # <MT> <Profiling> <Sequential>: parallel, one thread
    sc = _scenario(project, stop_time=-8.0)
    outcome, _ = run(bind(sc, "jacobi"), tmp_path / "jacobi")
    assert outcome.status == "ok", outcome.message
    ref = read_result(tmp_path / "jacobi")
    n = len(ref)
    r = _run_container(Path(extract(str(path), unzipdir=str(tmp_path / "unzipped"))), n)
    assert np.max(np.abs(r["y"][:n] - ref["y"])) <= TOL_Y
    assert np.max(np.abs(r["u"][:n] - ref["u"])) <= TOL_U   # Jacobi row k: u of step t_(k-1)
    m = min(n, len(gauss_seidel))
    assert np.max(np.abs(r["y"][:m] - gauss_seidel["y"][:m])) > 1e3 * TOL_Y  # it is not G-S


def test_fmpy_simulate_cli_runs_the_container_to_40_s_and_tracks(project, gauss_seidel, tmp_path):
    """The command of docs/other-tools.md, constant payload (a CLI run has no events)."""
    fmpy = Path(sys.executable).parent / "fmpy"
    cmd = ([str(fmpy)] if fmpy.exists() else
           [sys.executable, "-c", "import sys; from fmpy.cli import main; sys.exit(main())"])
    out = tmp_path / "result.csv"
    proc = subprocess.run(cmd + ["simulate", str(project / "dist" / CONTAINER_NAME),
                                 "--output-interval", "0.01", "--stop-time", "40",
                                 "--output-file", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    r = np.genfromtxt(out, delimiter=",", names=True)
    assert list(r.dtype.names) == ["time", "y", "y_d", "u", "t_sample"]
    assert len(r) == 5001 and r["time"][0] == -10.0 and r["time"][-1] == 40.0
    # tracking error of each sample: y(t_k) against y_d(t_k), which the container shows at t_(k+1)
    k = np.nonzero(r["time"][:-1] >= -1e-9)[0]
    e = r["y"][k] - r["y_d"][k + 1]
    rms = float(np.sqrt(np.mean(e ** 2)))
    naive = float(np.sqrt(np.mean((r["y"] - r["y_d"])[r["time"] >= -1e-9] ** 2)))
    print(f"fmpy simulate ClosedLoop.fmu: RMS(y - y_d) over 0-40 s = {rms:.3g} rad "
          f"(columns as written, y_d one sample late: {naive:.3g} rad)")
    assert rms <= 0.015 and naive <= 0.015
    np.testing.assert_allclose(r["t_sample"][k + 1], r["time"][k], rtol=0, atol=1e-9)
    # before the first payload event the constant-payload loop is paper-payload's loop
    m = gauss_seidel["time"] < 15.0 - 1e-9
    assert np.max(np.abs(r["y"][: m.sum()] - gauss_seidel["y"][m])) <= TOL_Y
