"""Fixtures shared by every test folder: the project's FMUs, each built once per session (never
into the working tree), and project roots holding copies of them (``nfbc_testing.builds``).

Plain helpers that test modules import are in the package ``nfbc_testing`` beside this file.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from nfbc_testing.builds import ProjectBuilds


@pytest.fixture(scope="session")
def project_builds(tmp_path_factory) -> ProjectBuilds:
    """The session's builds. Under pytest-xdist, in the run's temporary root shared by its
    workers (each FMU built once in the run)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    return ProjectBuilds(base / "project_fmus")


@pytest.fixture(scope="session")
def project_dist(project_builds, tmp_path_factory):
    """Factory ``project_dist(*names, packages=False, name="project")`` -> a new project root
    whose ``dist/`` holds copies of the FMUs ``names`` (and of the closed loop's packages)."""
    def make(*names: str, packages: bool = False, name: str = "project") -> Path:
        root = tmp_path_factory.mktemp(name)
        project_builds.dist(root / "dist", names, packages)
        return root
    return make
