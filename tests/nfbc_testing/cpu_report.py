"""Where the test suite's CPU goes: an opt-in pytest plugin and its report.

Each test process (every pytest-xdist worker) writes ``DIR/cpu-<worker>.json``: per test, the CPU
time of the process itself (all its threads) and of the child processes it reaped meanwhile
(subprocesses, C compilers, C importers), and the wall time; then its collection and its totals.
A child is counted when it is reaped: the processes of the session's Dask cluster
(tests/sweep/conftest.py) count at the end of the session, not in the tests that used them.

Usage (``NFBC_CPU_REPORT`` names DIR; the suite as ``make test`` runs it)::

    NFBC_CPU_REPORT=/tmp/cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python -m pytest -q -n 2 \\
        --dist loadgroup --no-loadscope-reorder -p nfbc_testing.cpu_report
    .venv/bin/python tests/nfbc_testing/cpu_report.py /tmp/cpu      # the table, by test file
"""
from __future__ import annotations

import json
import os
import resource
import sys
import time
from pathlib import Path

import pytest


def _cpu() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


class _Recorder:
    def __init__(self, out_dir: Path):
        self.out_dir = out_dir
        self.rows: list[tuple[str, float, float, float]] = []
        self.t0 = time.perf_counter()

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        (s0, c0), w0 = _cpu(), time.perf_counter()
        yield
        (s1, c1), w1 = _cpu(), time.perf_counter()
        self.rows.append((item.nodeid, s1 - s0, c1 - c0, w1 - w0))

    def pytest_collection_finish(self, session):
        s, c = _cpu()
        self.rows.append(("<collection>", s, c, time.perf_counter() - self.t0))

    def pytest_sessionfinish(self, session):
        s, c = _cpu()
        self.rows.append(("<total>", s, c, time.perf_counter() - self.t0))
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / f"cpu-{worker}.json").write_text(json.dumps(self.rows), encoding="utf-8")


def pytest_configure(config):
    out = os.environ.get("NFBC_CPU_REPORT")
    if out:
        config.pluginmanager.register(_Recorder(Path(out)), "nfbc_cpu_recorder")


def report(out_dir: Path) -> str:
    """The table of ``out_dir``'s files: per test file, own and children's CPU and wall [s]."""
    lines = []
    for path in sorted(Path(out_dir).glob("cpu-*.json")):
        rows = json.loads(path.read_text(encoding="utf-8"))
        by_file: dict[str, list[float]] = {}
        for nodeid, own, kids, wall in rows:
            if nodeid.startswith("<"):
                lines.append(f"{path.stem} {nodeid:<52} own {own:7.1f} children {kids:7.1f} "
                             f"wall {wall:7.1f}")
                continue
            acc = by_file.setdefault(nodeid.split("::")[0], [0.0, 0.0, 0.0])
            for i, v in enumerate((own, kids, wall)):
                acc[i] += v
        for name, (own, kids, wall) in sorted(by_file.items(), key=lambda kv: -sum(kv[1][:2])):
            lines.append(f"{path.stem} {name:<52} own {own:7.1f} children {kids:7.1f} "
                         f"wall {wall:7.1f}")
    return "\n".join(lines)


if __name__ == "__main__":
    print(report(Path(sys.argv[1])))
