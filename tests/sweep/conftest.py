"""Fixtures of the sweep tests: the session's project FMUs (tests/conftest.py), a base scenario
pointing at them, and one LocalCluster of two worker processes shared by the tests."""
from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from cosim.scenarios.schema import SCENARIO_DIR

HERE = Path(__file__).parent


@pytest.fixture(scope="session")
def sweep_fmus(project_builds, tmp_path_factory) -> dict[str, Path]:
    """The session's builds of the project's FMUs (never the working tree's dist/)."""
    return project_builds.dist(tmp_path_factory.mktemp("sweep_dist"), ("plant", "controller"))


@pytest.fixture(scope="session")
def payload_scenario(sweep_fmus, tmp_path_factory) -> Path:
    """paper-payload.toml with absolute paths of the session's FMUs (usable from any process),
    and, to keep the tests short, 2 s of commissioning (from -2 s) instead of 10 s."""
    text = (SCENARIO_DIR / "paper-payload.toml").read_text(encoding="utf-8")
    text, n = re.subn(r"(?m)^start_time = -10\.0.*$", "start_time = -2.0", text)
    assert n == 1
    text += "\n[start.controller]\ncommissioning_time = 2.0\nsettle_time = 0.5\n"
    text = re.sub(r'path = "dist/NeuroFuzzyController.fmu"',
                  f'path = "{sweep_fmus["controller"]}"', text)
    text = re.sub(r'path = "dist/FlexibleJointPlant.fmu"',
                  f'path = "{sweep_fmus["plant"]}"', text)
    assert str(sweep_fmus["plant"]) in text and str(sweep_fmus["controller"]) in text
    p = tmp_path_factory.mktemp("sweep_scenario") / "payload.toml"
    p.write_text(text, encoding="utf-8")
    return p


@pytest.fixture(scope="session")
def sleeper_fmu(tmp_path_factory) -> Path:
    from pythonfmu.builder import FmuBuilder

    out = tmp_path_factory.mktemp("sweep_standins")
    return Path(FmuBuilder.build_FMU(HERE / "standins" / "nfbc_sweep_sleeper.py", dest=out))


class _SharedCluster:
    """A real LocalCluster (two worker processes, one thread each), started for the first test
    that uses it and shared by the tests that follow it and use it too (make test runs them in a
    row: tests/conftest.py), closed as soon as the next test does not (an idle cluster still
    costs about 6 % of a core in heartbeats)."""

    def __init__(self):
        self._lc = None

    def address(self) -> str:
        if self._lc is None:
            import logging

            from distributed import LocalCluster

            self._lc = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                    dashboard_address=":0", silence_logs=logging.ERROR)
        return self._lc.scheduler_address

    def close(self) -> None:
        lc, self._lc = self._lc, None
        if lc is not None:
            lc.close()


_CLUSTER = _SharedCluster()


@pytest.fixture
def cluster() -> str:
    """The address of the shared LocalCluster (:class:`_SharedCluster`)."""
    return _CLUSTER.address()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
    yield
    if nextitem is None or "cluster" not in nextitem.fixturenames:
        _CLUSTER.close()


def pytest_sessionfinish(session):
    _CLUSTER.close()


@pytest.fixture
def write_study(tmp_path):
    def _write(text: str, name: str = "study.toml", **subs) -> Path:
        body = textwrap.dedent(text)
        for k, v in subs.items():
            body = body.replace("{" + k + "}", str(v))
        p = tmp_path / name
        p.write_text(body, encoding="utf-8")
        return p

    return _write
