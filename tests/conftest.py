"""Fixtures shared by every test folder: the project's FMUs, each built once per session (never
into the working tree), and project roots holding copies of them (``nfbc_testing.builds``).

Plain helpers that test modules import are in the package ``nfbc_testing`` beside this file.

Under pytest-xdist (``make test``: ``--dist loadgroup --no-loadscope-reorder``) the work is handed
out a test file at a time (its module fixtures computed once), grouped and ordered by
:func:`pytest_collection_modifyitems`: the files whose tests run studies on the shared Dask
cluster (fixture ``cluster``, tests/sweep/conftest.py) form one group, so one worker starts that
cluster once for all of them (and closes it after the last); that group goes first (it is the
longest), then the files holding ``slow`` tests, then the rest, so that no long file is left to
run alone at the end.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from nfbc_testing.builds import ProjectBuilds

CLUSTER_GROUP = "dask-cluster"   # the xdist group of the files that use the fixture ``cluster``


def pytest_collection_modifyitems(config, items):
    """One xdist group per test file, one for all the files using ``cluster``; those first,
    then the files with ``slow`` tests, then the others (each kept in collection order)."""
    files: dict = {}
    for item in items:
        files.setdefault(item.path, []).append(item)
    rank = {}
    for path, its in files.items():
        if any("cluster" in it.fixturenames for it in its):
            group, r = CLUSTER_GROUP, 0
        else:
            group = str(path.relative_to(config.rootpath))
            r = 1 if any(it.get_closest_marker("slow") for it in its) else 2
        for it in its:
            it.add_marker(pytest.mark.xdist_group(group))
        rank[path] = r
    order = {path: i for i, path in enumerate(files)}
    items.sort(key=lambda it: (rank[it.path], order[it.path]))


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
