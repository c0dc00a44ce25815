"""Shared fixtures of the FMU tests: the session's FMUs (tests/conftest.py) in a temporary directory
(never the working tree), and instances created through FMPy with a logger that keeps the FMU's
messages (``nfbc_testing.instances``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from fmpy import extract, read_model_description

from nfbc_testing.instances import instantiate as new_instance


@pytest.fixture(scope="session")
def fmus(project_builds, tmp_path_factory) -> dict[str, Path]:
    """``{"plant": path, "controller": path}``, with ClosedLoop.ssp and ClosedLoop.fmu beside
    them (the session's builds, copied: ``build_fmus`` of both)."""
    built = project_builds.dist(tmp_path_factory.mktemp("dist"), ("plant", "controller"),
                                packages=True)
    return {name: built[name] for name in ("plant", "controller")}


@pytest.fixture(scope="session")
def plant_fmu(fmus) -> Path:
    return fmus["plant"]


@pytest.fixture(scope="session")
def controller_fmu(fmus) -> Path:
    return fmus["controller"]


@pytest.fixture(scope="session")
def pid_fmu(fmus, project_builds) -> Path:
    """The PID baseline FMU, next to the others (for tests common to both controllers)."""
    return project_builds.dist(fmus["plant"].parent, ("pid",))["pid"]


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
    """Factory: ``instantiate("plant", name="p1")`` -> an instantiated
    :class:`nfbc_testing.instances.Instance` (loggingOn, messages kept in ``Instance.logs``);
    freed at the end of the test. ``"pid"`` unpacks the PID baseline FMU on first use (fixture
    ``pid_fmu``)."""
    created = []

    def make(which="plant", name="instance", logging_on=True):
        if which not in unzipped:
            path = request.getfixturevalue(f"{which}_fmu")
            directory = extract(str(path), unzipdir=str(tmp_path_factory.mktemp(f"unzip_{which}")))
            unzipped[which] = (directory, read_model_description(str(path)))
        inst = new_instance(*unzipped[which], name, logging_on)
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
