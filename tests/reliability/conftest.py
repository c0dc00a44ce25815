"""Fixtures of the reliability tests: the session's plant and controller FMUs (tests/conftest.py)
in a temporary directory (never the working tree), unpacked once, and an ``instantiate`` factory
(``nfbc_testing.instances``; messages from fmi2Error up by default)."""
from __future__ import annotations

from pathlib import Path

import pytest
from fmpy import extract, read_model_description

from nfbc_testing.instances import FMI2_ERROR, Instance
from nfbc_testing.instances import instantiate as new_instance


@pytest.fixture(scope="session")
def project_fmus(project_builds, tmp_path_factory) -> dict[str, Path]:
    """``{"plant": path, "controller": path}``, built from the working tree."""
    return project_builds.dist(tmp_path_factory.mktemp("reliability_dist"), ("plant", "controller"))


@pytest.fixture(scope="session")
def unpacked(project_fmus, tmp_path_factory):
    """``which -> (directory, model description)``."""
    out = {}
    for name, path in project_fmus.items():
        directory = extract(str(path), unzipdir=str(tmp_path_factory.mktemp(f"unpacked_{name}")))
        out[name] = (directory, read_model_description(str(path)))
    return out


@pytest.fixture
def instantiate(unpacked):
    """Factory ``instantiate("controller", name=...)`` -> :class:`Instance`; freed after the test
    (unless it went fatal)."""
    created: list[Instance] = []

    def make(which: str = "controller", name: str = "instance", logging_on: bool = True):
        inst = new_instance(*unpacked[which], name, logging_on, min_status=FMI2_ERROR)
        created.append(inst)
        return inst

    yield make
    for inst in created:
        inst.free()
