"""Killing `nfbc run` with SIGINT or SIGTERM: the run stops between two steps, result.csv holds every
finished step (rows consecutive from the start, none torn), summary.json says "interrupted", the
exit status is 130."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cosim.engine.recorder import read_result

from nfbc_testing.instances import ROOT

PAPER_100S = ROOT / "cosim" / "scenarios" / "paper-100s.toml"


@pytest.fixture(scope="module")
def paper_100s(project_fmus, tmp_path_factory) -> Path:
    """cosim/scenarios/paper-100s.toml with the FMU paths pointing at the session's fresh builds,
    run for 1000 s instead of 100 s: the whole 100 s now takes about a second, so the signal must
    not arrive after the end of the run."""
    text = PAPER_100S.read_text(encoding="utf-8")
    assert "\nstop_time = 100.0" in text
    text = text.replace("\nstop_time = 100.0", "\nstop_time = 1000.0", 1)
    for rel, which in (("dist/NeuroFuzzyController.fmu", "controller"),
                       ("dist/FlexibleJointPlant.fmu", "plant")):
        assert f'"{rel}"' in text
        text = text.replace(f'"{rel}"', f'"{project_fmus[which]}"')
    path = tmp_path_factory.mktemp("scenario") / "paper-100s.toml"
    path.write_text(text, encoding="utf-8")
    return path


def _rows_on_disk(csv: Path) -> int:
    try:
        return max(0, csv.read_bytes().count(b"\n") - 1)
    except FileNotFoundError:
        return 0


def test_killed_runs_keep_consecutive_rows_and_say_interrupted(paper_100s, tmp_path):
    """One run killed with SIGINT, one with SIGTERM (side by side, to save time)."""
    nfbc = Path(sys.executable).parent / "nfbc"
    cmd = [str(nfbc)] if nfbc.exists() else [sys.executable, "-m", "cosim.cli"]
    runs = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            out = tmp_path / sig.name
            runs[sig] = (out, subprocess.Popen(
                [*cmd, "run", str(paper_100s), "--out", str(out), "--quiet", "--no-figures"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        deadline = time.monotonic() + 90
        for sig, (out, proc) in runs.items():
            # stepping has begun once the first flush (100 rows) is on disk; then ~1 s more
            while _rows_on_disk(out / "result.csv") < 100 and time.monotonic() < deadline:
                assert proc.poll() is None, proc.communicate()
                time.sleep(0.05)
        time.sleep(1.0)
        for sig, (out, proc) in runs.items():
            proc.send_signal(sig)
        results = {sig: proc.communicate(timeout=60) for sig, (out, proc) in runs.items()}
    finally:
        for _out, proc in runs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()

    for sig, (out, proc) in runs.items():
        stderr = results[sig][1]
        assert proc.returncode == 130, (sig.name, stderr)
        assert "Traceback" not in stderr and "run interrupted" in stderr, (sig.name, stderr)

        summary = json.loads((out / "summary.json").read_text())
        assert summary["status"] == "interrupted", (sig.name, summary["message"])
        n = summary["steps_completed"]
        assert 100 <= n < summary["steps"]
        assert summary["rows"] == n and f"after {n} of" in summary["message"]

        text = (out / "result.csv").read_text()
        assert text.endswith("\n"), sig.name                  # no torn last line
        res = read_result(out)
        assert len(res) == n, sig.name
        k = np.rint((res["time"] - summary["start_time"]) / summary["step"])
        np.testing.assert_array_equal(k, np.arange(n))         # consecutive from the start
        assert np.all(np.isfinite(res["u"])) and np.all(np.isfinite(res["y"]))
