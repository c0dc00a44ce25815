"""The figure process of ``nfbc run`` (cosim.engine.figure_process): it draws the figures a run
would draw in-process, and never outlives its run: not when the run draws nothing, not on Ctrl-C,
not when ``nfbc`` is killed."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cosim.engine.figure_process import FigureProcess, active
from cosim.engine.figures import make_figures
from cosim.engine.recorder import CsvRecorder

from nfbc_testing.instances import ROOT
from nfbc_testing.loops import loop_text

posix_only = pytest.mark.skipif(not Path("/proc/self/stat").exists(),
                                reason="reads the process table in /proc")


def _write_run(directory: Path, n: int = 3000) -> None:
    t = np.arange(n) * 0.01 - 5.0
    yd = np.where(t > 0, np.sin(t), 0.0)
    cols = {"y": yd + 0.01 * np.cos(7 * t), "y_d": yd, "u": np.cos(t), "m_p": np.ones(n),
            "x_d[2]": np.cos(t), "x_d[3]": -np.sin(t), "x_d[4]": -np.cos(t)}
    with CsvRecorder(directory, list(cols)) as rec:
        for k in range(n):
            rec.write_row(t[k], [c[k] for c in cols.values()])
    (directory / "summary.json").write_text(json.dumps({"sample_offsets": {}}))


def _state(pid: int) -> str | None:
    """The process's state letter in /proc (Z: exited, not yet reaped), None once gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return None


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(entry.name))
    return out


def _gone(pid: int, within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if _state(pid) in (None, "Z"):
            return True
        time.sleep(0.05)
    return False


def test_the_process_draws_what_make_figures_draws_in_process(tmp_path):
    here, there = tmp_path / "here", tmp_path / "there"
    for d in (here, there):
        d.mkdir()
        _write_run(d)
    expected = make_figures(here)
    with FigureProcess() as process:
        assert active() is process
        drawn = make_figures(there)               # the default call: handed to the process
        assert process.returncode == 0 and active() is None
    assert active() is None
    assert [p.name for p in drawn] == [p.name for p in expected] == [
        "fig5_tracking.png", "fig6_membership.png", "fig8_controls.png"]
    assert all(p.parent == there.resolve() for p in drawn)
    for a, b in zip(expected, drawn):
        assert a.read_bytes() == b.read_bytes(), a.name
    assert not list(there.glob("*.tmp"))


def test_a_block_left_without_drawing_ends_the_process_and_its_group(tmp_path):
    t0 = time.monotonic()
    with FigureProcess() as process:
        pid = process._proc.pid
    assert time.monotonic() - t0 < 5.0            # killed, not waited for
    assert process.returncode is not None and _gone(pid, 1.0)
    if os.name == "posix":
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)                     # nothing left in its process group


def test_a_failed_drawing_says_why(tmp_path):
    """A file of the run that cannot be read is the OSError an in-process drawing raises (nfbc
    reports it on one line), not the drawing process's traceback."""
    from cosim.engine.figures import make_figures

    with pytest.raises(OSError) as here:
        make_figures(tmp_path, processes=1)       # no result.csv there
    with FigureProcess() as process:
        with pytest.raises(OSError, match="result.csv") as there:
            process.draw(tmp_path)
    assert "Traceback" not in str(there.value)
    assert " ".join(str(here.value).split()) == str(there.value)


def test_nfbc_run_draws_through_the_process(standins, write_scenario, tmp_path):
    """The stand-in loop records no y_d: of the figures, only the membership functions."""
    scenario = write_scenario(loop_text(), standins)
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(scenario), "--out",
                           str(out), "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["fig6_membership.png", "result.csv",
                                                     "summary.json"]


@pytest.fixture(scope="module")
def long_scenario(project_builds, tmp_path_factory) -> Path:
    """paper-100s on the session's FMUs, run for 1000 s (long enough to be interrupted)."""
    dist = project_builds.dist(tmp_path_factory.mktemp("figure_process_dist"),
                               ("plant", "controller"))
    text = (ROOT / "cosim" / "scenarios" / "paper-100s.toml").read_text(encoding="utf-8")
    text = text.replace("\nstop_time = 100.0", "\nstop_time = 1000.0", 1)
    text = text.replace('"dist/NeuroFuzzyController.fmu"', f'"{dist["controller"]}"')
    text = text.replace('"dist/FlexibleJointPlant.fmu"', f'"{dist["plant"]}"')
    path = tmp_path_factory.mktemp("figure_process_scenario") / "paper-1000s.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _start_run(scenario: Path, out: Path):
    """``nfbc run`` in its own session (as a shell runs a foreground job), with its figure
    process found among its children once the run steps."""
    proc = subprocess.Popen([sys.executable, "-m", "cosim.cli", "run", str(scenario), "--out",
                             str(out), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 90
    csv = out / "result.csv"
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        if csv.exists() and csv.stat().st_size > 20_000:
            children = _children(proc.pid)
            assert len(children) == 1, children
            return proc, children[0]
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the run did not start stepping")


@posix_only
def test_ctrl_c_ends_the_run_and_its_figure_process(long_scenario, tmp_path):
    out = tmp_path / "run"
    proc, worker = _start_run(long_scenario, out)
    try:
        os.killpg(proc.pid, signal.SIGINT)        # what the terminal sends its foreground job
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    assert not list(out.glob("*.png")) and not list(out.glob("*.tmp"))
    assert _state(worker) is None                 # ended and reaped by nfbc
    with pytest.raises(ProcessLookupError):
        os.killpg(worker, 0)


@posix_only
def test_the_figure_process_ends_when_nfbc_is_killed(long_scenario, tmp_path):
    out = tmp_path / "run"
    proc, worker = _start_run(long_scenario, out)
    proc.kill()                                   # no cleanup: the pipe to the process closes
    proc.communicate()
    try:
        assert _gone(worker, 10.0)
    finally:
        if _state(worker) not in (None, "Z"):
            os.killpg(worker, signal.SIGKILL)
    assert not list(out.glob("*.png"))


@posix_only
def test_figures_are_drawn_here_if_the_process_ended_early(tmp_path, capsys):
    _write_run(tmp_path)
    with FigureProcess() as process:
        os.kill(process._proc.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while _state(process._proc.pid) != "Z" and time.monotonic() < deadline:
            time.sleep(0.01)                      # ended, not yet waited for
        drawn = make_figures(tmp_path)
    assert [p.name for p in drawn] == ["fig5_tracking.png", "fig6_membership.png",
                                       "fig8_controls.png"]
    assert "figure process ended early" in capsys.readouterr().err
