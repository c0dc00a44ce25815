"""The `nfbc` command line: exit codes, one-line errors without tracebacks, a run end to end."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from cosim.cli import main

from nfbc_testing.loops import loop_text

ROOT = Path(__file__).resolve().parents[2]


def nfbc(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "cosim.cli", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def assert_one_line_error(proc, fragment):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("nfbc: error: ")
    assert fragment in lines[0]


@pytest.fixture
def loop_file(standins, write_scenario):
    return write_scenario(loop_text(), standins)


def test_broken_inputs_exit_2_with_one_line(standins, write_scenario, loop_file, tmp_path):
    out = tmp_path / "out"
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("stop_time = [1.0\n")
    unknown_key = write_scenario(loop_text() + "\nspeed = 3\n", standins, "unk.toml")
    missing = write_scenario(loop_text().replace("{integrator}", str(tmp_path / "gone.fmu")),
                             {}, "missing.toml")
    notzip = write_scenario(loop_text().replace("{integrator}", str(standins["notzip"])),
                            standins, "notzip.toml")
    nomd = write_scenario(loop_text().replace("{integrator}", str(standins["nomd"])),
                          standins, "nomd.toml")
    cases = [
        (("run", "no-such-scenario", "--out", out), "unknown scenario 'no-such-scenario'"),
        (("run", tmp_path / "absent.toml", "--out", out), "scenario file not found"),
        (("run", bad_toml, "--out", out), "bad.toml: invalid TOML"),
        (("run", unknown_key, "--out", out), "unknown key 'speed'"),
        (("run", missing, "--out", out), "FMU not found"),
        (("run", notzip, "--out", out), "not an FMU (not a zip file)"),
        (("run", nomd, "--out", out), "not an FMU (no modelDescription.xml)"),
        (("run", loop_file, "--out", out, "--set", "controller.c[1]=20"),
         "has no variable 'c[1]'"),
        (("run", loop_file, "--out", out, "--set", "controler.K=20"), "unknown instance"),
        (("run", loop_file, "--out", out, "--set", "controller.K"), "expected instance.variable"),
        (("run", loop_file, "--out", out, "--set", "controller.K=fast"), "must be a number"),
        (("run", loop_file, "--out", out, "--stop-time", "0.333"), "whole number of steps"),
        (("run", loop_file, "--out", out, "--engine", "libcosim", "--algorithm",
          "gauss-seidel"), "Jacobi"),
        (("run", loop_file), "--out"),
        (("run", loop_file, "--out", out, "--engine", "simulink"), "invalid choice"),
        (("validate", standins["notzip"]), "not an FMU (not a zip file)"),
        (("validate", tmp_path / "nothing.fmu"), "FMU not found"),
        (("frobnicate",), "invalid choice"),
    ]
    for args, fragment in cases:
        assert_one_line_error(nfbc(*args), fragment)
    assert not (out / "result.csv").exists()


def test_run_ok_writes_results_and_reports(loop_file, tmp_path):
    out = tmp_path / "run"
    proc = nfbc("run", loop_file, "--out", out, "--no-figures", "--set", "controller.K=4",
                "--stop-time", "0.5")
    assert proc.returncode == 0, proc.stderr
    assert "ok, 50 rows" in proc.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["start_values"]["controller.K"] == 4.0
    assert summary["stop_time"] == 0.5
    header = (out / "result.csv").read_text().splitlines()[0]
    assert header == '"time","y","u","u_in","y_meas","t_last"'


def test_a_short_run_neither_shows_nor_imports_the_progress_bar(loop_file, tmp_path):
    code = ("import sys; from cosim.cli import main; "
            f"rc = main(['run', {str(loop_file)!r}, '--out', {str(tmp_path / 'r')!r}, "
            "'--no-figures', '--stop-time', '0.5']); "
            "print('tqdm imported:', 'tqdm' in sys.modules); sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "ok, 50 rows" in proc.stdout and "tqdm imported: False" in proc.stdout
    assert "step" not in proc.stderr


def test_a_run_longer_than_the_delay_shows_the_progress_bar(loop_file, tmp_path, monkeypatch,
                                                            capsys):
    import cosim.cli

    monkeypatch.setattr(cosim.cli, "BAR_DELAY", 0.0)
    assert main(["run", str(loop_file), "--out", str(tmp_path / "b"), "--no-figures",
                 "--stop-time", "0.5"]) == 0
    err = capsys.readouterr().err
    assert "step" in err and "/50" in err          # tqdm's bar: "... k/50 [..., step/s]"


def test_quiet_run_prints_nothing(loop_file, tmp_path):
    proc = nfbc("run", loop_file, "--out", tmp_path / "q", "--quiet", "--no-figures",
                "--algorithm", "jacobi")
    assert proc.returncode == 0 and proc.stdout == "" and proc.stderr == ""


def test_failed_run_exits_1_with_the_fmu_message(standins, write_scenario, tmp_path):
    text = """
        stop_time = 2.0
        [fmus.f]
        path = "{faulty}"
        [start.f]
        fail_at = 1.0
    """
    scen = write_scenario(text, standins, "fail.toml")
    for engine in ("fmpy", "libcosim"):
        out = tmp_path / engine
        proc = nfbc("run", scen, "--out", out, "--engine", engine, "--no-figures")
        assert proc.returncode == 1, proc.stderr
        assert "Traceback" not in proc.stderr
        first = proc.stderr.strip().splitlines()[0]
        assert first.startswith("nfbc: error: run error: f: ")
        assert "stand-in refuses the step at t=1" in first
        rows = (out / "result.csv").read_text().splitlines()[1:]
        assert len(rows) == 101 and rows[-1].startswith("1.0,")
        assert json.loads((out / "summary.json").read_text())["status"] == "error"


def test_validate_reports_problems_with_nonzero_exit(standins):
    # pythonfmu 0.7.0 FMUs lack InitialUnknowns: FMPy's validation reports it
    proc = nfbc("validate", standins["gain"])
    assert proc.returncode == 1
    assert "InitialUnknowns" in proc.stdout and "Traceback" not in proc.stderr


def test_list_shows_the_paper_scenarios():
    proc = nfbc("list")
    assert proc.returncode == 0
    names = {line.split()[0]: line for line in proc.stdout.splitlines()}
    assert "paper-payload" in names and "paper-100s" in names
    assert "15 s" in names["paper-payload"]


def test_main_in_process_returns_exit_codes(loop_file, tmp_path, capsys):
    assert main(["run", str(loop_file), "--out", str(tmp_path / "m"), "--quiet",
                 "--no-figures"]) == 0
    assert main(["run", "no-such", "--out", str(tmp_path / "m")]) == 2
    assert "unknown scenario" in capsys.readouterr().err


def test_figures_are_made_after_a_successful_run(loop_file, tmp_path, monkeypatch):
    import types

    calls = []
    fake = types.ModuleType("cosim.engine.figures")
    fake.make_figures = lambda run_dir: calls.append(Path(run_dir))
    monkeypatch.setitem(sys.modules, "cosim.engine.figures", fake)
    out = tmp_path / "fig"
    assert main(["run", str(loop_file), "--out", str(out), "--quiet"]) == 0
    assert calls == [out]
    assert main(["run", str(loop_file), "--out", str(out), "--quiet", "--no-figures"]) == 0
    assert calls == [out]


def test_run_step_overrides_the_communication_step(loop_file, tmp_path):
    out = tmp_path / "fine"
    proc = nfbc("run", loop_file, "--out", out, "--no-figures", "--step", "0.005",
                "--stop-time", "0.5", "--quiet")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step"] == 0.005 and summary["rows"] == 100
    bad = nfbc("run", loop_file, "--out", tmp_path / "bad", "--step", "0.003")
    assert_one_line_error(bad, "--step")
