"""Shared fixtures of the FMU tests: the FMUs are built once per session into a temporary directory
(never into the working tree), and instances are created through FMPy with a logger that keeps the
FMU's messages."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy import fmi2
from fmpy.fmi2 import FMU2Slave

from cosim.build import build_fmus


@pytest.fixture(scope="session")
def fmus(tmp_path_factory) -> dict[str, Path]:
    """``{"plant": path, "controller": path}``; the controller only once its sources exist."""
    return build_fmus(tmp_path_factory.mktemp("dist"))


@pytest.fixture(scope="session")
def plant_fmu(fmus) -> Path:
    return fmus["plant"]


@pytest.fixture(scope="session")
def controller_fmu(fmus) -> Path:
    if "controller" not in fmus:
        pytest.skip("fmu_src/controller_fmu.py does not exist yet")
    return fmus["controller"]


@pytest.fixture(scope="session")
def pid_fmu(fmus) -> Path:
    """The PID baseline FMU, built next to the others (for tests common to both controllers)."""
    from cosim.build import build_fmu

    return build_fmu("pid", fmus["plant"].parent)


@dataclass
class Instance:
    """An FMPy co-simulation instance with its value references and captured log messages."""

    fmu: FMU2Slave
    vr: dict[str, int]
    logs: list[tuple[int, str, str]] = field(default_factory=list)
    _callbacks: object = None  # the ctypes callbacks must outlive the instance
    freed: bool = False

    def free(self):
        if not self.freed:
            self.freed = True
            self.fmu.fmi2FreeInstance(self.fmu.component)

    def set(self, **values):
        for name, value in values.items():
            self.fmu.setReal([self.vr[name]], [float(value)])

    def get(self, *names) -> list[float]:
        return self.fmu.getReal([self.vr[n] for n in names])

    def messages(self, min_status=0) -> str:
        return "\n".join(m for status, _, m in self.logs if status >= min_status)

    def initialize(self, start_time=0.0, **start_values):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        self.set(**start_values)
        self.fmu.exitInitializationMode()


@pytest.fixture(scope="session")
def unzipped(fmus, tmp_path_factory):
    """Extracted FMU directories and model descriptions, one per FMU."""
    out = {}
    for name, path in fmus.items():
        directory = extract(str(path), unzipdir=str(tmp_path_factory.mktemp(f"unzip_{name}")))
        out[name] = (directory, read_model_description(str(path)))
    return out


@pytest.fixture
def instantiate(unzipped, request, tmp_path_factory):
    """Factory: ``instantiate("plant", name="p1")`` -> an instantiated :class:`Instance`
    (loggingOn, messages kept in ``Instance.logs``); freed at the end of the test. ``"pid"``
    builds the PID baseline FMU on first use (fixture ``pid_fmu``)."""
    created = []

    def make(which="plant", name="instance", logging_on=True) -> Instance:
        if which not in unzipped:
            path = request.getfixturevalue(f"{which}_fmu")
            directory = extract(str(path), unzipdir=str(tmp_path_factory.mktemp(f"unzip_{which}")))
            unzipped[which] = (directory, read_model_description(str(path)))
        directory, md = unzipped[which]
        logs: list = []

        def logger(env, instance_name, status, category, message):
            text = message.decode("utf-8", "replace") if message else ""
            logs.append((status, (category or b"").decode(), text))

        callbacks = fmi2.fmi2CallbackFunctions()
        callbacks.logger = fmi2.fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(fmi2.calloc)
        callbacks.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(fmi2.free)
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                        modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
        fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)
        inst = Instance(fmu, {v.name: v.valueReference for v in md.modelVariables}, logs, callbacks)
        created.append(inst)
        return inst

    yield make
    for inst in created:
        inst.free()


def _venv_command(name: str, entry: str) -> list[str]:
    script = Path(sys.executable).parent / name
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", f"import sys; {entry}; sys.exit(main())"]


@pytest.fixture(scope="session")
def fmpy_cmd() -> list[str]:
    """The ``fmpy`` command of this interpreter's environment."""
    return _venv_command("fmpy", "from fmpy.cli import main")


@pytest.fixture(scope="session")
def fmutool_cmd() -> list[str]:
    """The ``fmutool`` command of this interpreter's environment."""
    return _venv_command("fmutool", "from fmu_manipulation_toolbox.cli.fmutool import fmutool as main")


@pytest.fixture(scope="session")
def run():
    """``run(cmd, **kw)``: subprocess with captured text output and a timeout."""
    def _run(cmd, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=300, **kw)
    return _run
