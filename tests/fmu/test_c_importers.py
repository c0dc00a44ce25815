"""Every FMU ``nfbc build`` writes, in two independent C importers run as a user runs them: fmusim
(the Modelica Association's reference importer) and fmuCheck (the FMI Compliance Checker), with a
clean environment (``env -i HOME PATH``), no option beyond step and stop time.

Checked: exit status 0 (no crash, also not at exit), every output finite in every row, the numbers
equal to FMPy's ``simulate_fmu`` with the same settings (relative 1e-12: the tools print 16-17
digits), ClosedLoop.fmu tracking (RMS of y - y_d over 5-20 s <= 0.03 rad), and the controller run
alone (constant y = 0: a stuck sensor) stopping with its reason shown at the tools' default log
settings.

The importers are looked for in ``$NFBC_FMI_TOOLS``, else ``../shared/tools/bin`` from the project
root. When they are missing the tests skip, saying so, unless ``NFBC_REQUIRE_FMI_TOOLS=1`` (set by
.ci/run): then a missing importer is a failure.
"""
from __future__ import annotations

import functools
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.build import FMU_SPECS
from fmu_src.core.config_file import default_config

REPO = Path(__file__).resolve().parents[2]
TOOLS_ENV, REQUIRE_ENV = "NFBC_FMI_TOOLS", "NFBC_REQUIRE_FMI_TOOLS"
H = 0.01
# FMU -> stop time (s). The controller alone stops itself at 2.6 s (see the test below).
STOP = {"FlexibleJointPlant": 3.0, "DcMotorArm": 3.0, "NeuroFuzzyController": 2.0,
        "PidController": 3.0, "ExactModelController": 3.0, "ClosedLoop": 20.0}
RTOL = 1e-12


def tools_dir() -> Path:
    return Path(os.environ.get(TOOLS_ENV) or REPO.parent / "shared" / "tools" / "bin")


def tool(name: str) -> Path:
    path = tools_dir() / name
    if path.is_file() and os.access(path, os.X_OK):
        return path
    why = (f"{name} not found in {tools_dir()} (the importers of ../shared/tools/bin; set "
           f"{TOOLS_ENV} to their directory)")
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{why}; {REQUIRE_ENV}=1 makes that a failure")
    pytest.skip(why)


def clean_env() -> dict[str, str]:
    return {"HOME": os.environ.get("HOME", "/"), "PATH": os.environ.get("PATH", "/usr/bin:/bin")}


@pytest.fixture(scope="module")
def dist(project_builds, tmp_path_factory) -> dict[str, Path]:
    """Every FMU of ``nfbc build`` (with ClosedLoop.fmu), the session's builds in a temporary
    dist/ (once the importers are known to be there)."""
    tool("fmusim"), tool("fmuCheck.linux64")
    out = tmp_path_factory.mktemp("dist")
    project_builds.dist(out, tuple(FMU_SPECS), packages=True)
    built = {p.stem: p for p in out.glob("*.fmu")}
    assert sorted(built) == sorted(STOP), "a new FMU needs a stop time here"
    return built


def read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, encoding="utf-8") as f:
        names = [n.strip().strip('"') for n in f.readline().strip().split(",")]
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(names)}


def run_fmusim(fmu: Path, stop: float, work: Path) -> tuple[dict, str]:
    out = work / f"fmusim_{fmu.stem}.csv"
    proc = subprocess.run([str(tool("fmusim")), "--interface-type", "cs", "--output-interval",
                           repr(H), "--stop-time", repr(stop), "--output-file", str(out), str(fmu)],
                          capture_output=True, text=True, timeout=900, env=clean_env(), cwd=work)
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-3000:], proc.stderr[-3000:])
    return read_csv(out), proc.stdout + proc.stderr


def run_fmucheck(fmu: Path, stop: float, work: Path) -> tuple[dict, str]:
    out, log = work / f"fmucheck_{fmu.stem}.csv", work / f"fmucheck_{fmu.stem}.log"
    proc = subprocess.run([str(tool("fmuCheck.linux64")), "-k", "cs", "-h", repr(H), "-s",
                           repr(stop), "-o", str(out), "-e", str(log), str(fmu)],
                          capture_output=True, text=True, timeout=900, env=clean_env(), cwd=work)
    text = log.read_text(errors="replace") if log.exists() else ""
    assert proc.returncode == 0, (proc.returncode, proc.stdout[-2000:], text[-3000:])
    assert "0 Error(s)" in text and "Fatal" not in text, text[-3000:]
    return read_csv(out), text


_REFERENCE = """
import sys, numpy as np, fmpy
r = fmpy.simulate_fmu(sys.argv[1], stop_time=float(sys.argv[2]), output_interval=float(sys.argv[3]),
                      logger=lambda *a: None)
np.savez(sys.argv[4], **{name: np.asarray(r[name], dtype=float) for name in r.dtype.names})
"""


@functools.lru_cache(maxsize=None)
def fmpy_reference(fmu: Path, stop: float) -> dict[str, np.ndarray]:
    """FMPy's ``simulate_fmu`` with the tools' settings (once per FMU), in a fresh interpreter:
    simulate_fmu unpacks into a temporary directory it deletes afterwards, and the FMUs' entry
    modules would stay imported from there in this process (docs/fmu-hosting.md, several FMUs)."""
    out = fmu.with_name(f"{fmu.stem}_fmpy.npz")
    subprocess.run([sys.executable, "-c", _REFERENCE, str(fmu), repr(stop), repr(H), str(out)],
                   check=True, capture_output=True, text=True, timeout=900)
    with np.load(out) as data:
        return {name: data[name] for name in data.files}


def assert_finite(result: dict, where: str) -> None:
    for name, column in result.items():
        bad = ~np.isfinite(column)
        assert not bad.any(), f"{where}: {name} not finite in {int(bad.sum())} rows"


def assert_equal_to_fmpy(result: dict, reference: dict, where: str) -> int:
    """Rows matched by time (the tools accumulate time: within 1e-9 s); returns rows compared.
    Every row must have its FMPy row, but the last one after a discarded step (fmuCheck writes a
    row at the end of the step it could not take)."""
    t_ref, t = reference["time"], result["time"]
    idx = np.searchsorted(t_ref, t - 1e-9)
    ok = (idx < len(t_ref)) & (np.abs(t_ref[np.minimum(idx, len(t_ref) - 1)] - t) <= 1e-9)
    missing = np.flatnonzero(~ok)
    assert len(missing) == 0 or (missing.tolist() == [len(t) - 1] and t[-1] > t_ref[-1]), \
        f"{where}: rows at t={t[missing][:5]} have no FMPy row at the same time"
    rows = idx[ok]
    names = [n for n in result if n != "time"]
    assert names and all(n in reference for n in names), (names, list(reference))
    for name in names:
        got, want = result[name][ok], reference[name][rows]
        err = np.abs(got - want) / np.maximum(1.0, np.abs(want))
        assert err.max() <= RTOL, f"{where}: {name} differs from FMPy by {err.max():.3g} " \
                                  f"(relative) at t={result['time'][ok][err.argmax()]}"
    return int(ok.sum())


@pytest.mark.parametrize("importer", ["fmusim", "fmuCheck"])
@pytest.mark.parametrize("name", sorted(STOP))
def test_fmu_runs_in_c_importer_with_fmpys_numbers(dist, tmp_path, name, importer):
    fmu, stop = dist[name], STOP[name]
    run = run_fmusim if importer == "fmusim" else run_fmucheck
    result, _log = run(fmu, stop, tmp_path)
    assert len(result["time"]) >= 50, len(result["time"])
    assert_finite(result, f"{importer} {name}")
    n = assert_equal_to_fmpy(result, fmpy_reference(fmu, stop), f"{importer} {name}")
    assert n >= 50
    if name == "ClosedLoop":
        t, e = result["time"], result["y"] - result["y_d"]
        window = (t >= 5.0) & (t <= 20.0)     # fmuCheck writes at most about 500 rows
        rms = math.sqrt(float(np.mean(e[window] ** 2)))
        assert window.sum() >= 300 and rms <= 0.03, (int(window.sum()), rms)


@pytest.mark.parametrize("importer", ["fmusim", "fmuCheck"])
def test_controller_alone_says_why_it_stops(dist, tmp_path, importer):
    """fmusim and fmuCheck feed the controller its start value y = 0, at h = T: a stuck or
    unconnected sensor. Commissioning's gain probe doubles its torque every probe_doubling seconds
    from probe_u0 up to probe_u_max, holds it for probe_hold, and then, y not having changed once,
    refuses the next step (fmi2Discard, fmi2Terminated true) and says why at fmi2Error, which both
    tools show with their default settings."""
    cfg = default_config()
    assert cfg.commissioning == "adaptive"
    probe = cfg.probe_doubling * math.log2(cfg.probe_u_max / cfg.probe_u0)
    probe = math.ceil(probe / cfg.T - 1e-9) * cfg.T          # the sample that reaches probe_u_max
    refused = probe + cfg.probe_hold + cfg.T        # the step that starts after the hold's end
    run = run_fmusim if importer == "fmusim" else run_fmucheck
    result, log = run(dist["NeuroFuzzyController"], 12.0, tmp_path)
    # fmusim's last row is the refused step's start, fmuCheck's the row before it
    last = result["time"][-1]
    assert refused - cfg.T - 1e-9 <= last <= refused + 1e-9, (last, refused)
    assert "measurement y stuck at 0.0" in log and "has not changed once" in log, log[-2000:]
