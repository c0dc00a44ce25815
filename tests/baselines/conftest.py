"""Shared fixtures of the baseline tests: the session's FMUs (tests/conftest.py) in a temporary
project root (``<root>/dist``, where the shipped scenarios look for them), never the working tree;
instances through ``nfbc_testing.instances``."""
from __future__ import annotations

from pathlib import Path

import pytest

from nfbc_testing.instances import instantiate as new_instance

ALL = ("plant", "controller", "dc_motor", "pid", "exact")


@pytest.fixture(scope="session")
def baseline_root(project_dist) -> Path:
    """A project root whose dist/ holds the session's plant, controller, DC-motor, PID and
    exact-model FMUs."""
    return project_dist(*ALL)


@pytest.fixture(scope="session")
def dist(baseline_root) -> Path:
    return baseline_root / "dist"


@pytest.fixture(scope="session")
def unpacked(tmp_path_factory):
    """``unpacked(path) -> (directory, model description)``, each FMU file extracted once."""
    from fmpy import extract, read_model_description

    cache = {}

    def get(path):
        key = str(path)
        if key not in cache:
            directory = extract(key, unzipdir=str(tmp_path_factory.mktemp("unzip")))
            cache[key] = (directory, read_model_description(key))
        return cache[key]
    return get


@pytest.fixture
def instantiate(unpacked):
    """Factory ``instantiate(fmu_path, name)`` of instances (loggingOn), freed after the test."""
    created = []

    def make(path, name="instance"):
        inst = new_instance(*unpacked(path), name)
        created.append(inst)
        return inst

    yield make
    for inst in created:
        inst.free()
