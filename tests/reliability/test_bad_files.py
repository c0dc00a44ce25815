"""Broken scenario and study files, wrong FMU paths, corrupt and hostile FMU archives: refused by
`nfbc run` / `nfbc sweep` / `nfbc validate` before anything runs, with a one-line error and exit 2
(the cases tests/cosim/test_cli.py already covers are not repeated here)."""
from __future__ import annotations

import shutil
import stat
import subprocess
import sys
import zipfile
from pathlib import Path

import fmpy
import pytest

from cosim.cli import main
from cosim.scenarios.fmu_files import read_model
from cosim.scenarios.schema import ScenarioError

from nfbc_testing.instances import ROOT

EVIL = "nfbc_zip_slip_evil.txt"   # the name every hostile entry tries to write


# ------------------------------------------------------------------------ hostile and broken FMUs
def _copy_with(src: Path, dst: Path, name: str, data: bytes = b"evil\n",
               attr: int | None = None) -> Path:
    """``src`` plus one entry ``name`` (written verbatim: zipfile keeps '..' and '/' in writestr)."""
    shutil.copy(src, dst)
    with zipfile.ZipFile(dst, "a") as zf:
        info = zipfile.ZipInfo(name)
        if attr is not None:
            info.external_attr = attr << 16
        zf.writestr(info, data)
    assert name in zipfile.ZipFile(dst).namelist()
    return dst


def _flip(src: Path, dst: Path, member: str, at: int = 50) -> Path:
    """``src`` with 16 bytes of ``member``'s compressed data inverted (CRC no longer matches)."""
    data = bytearray(src.read_bytes())
    with zipfile.ZipFile(src) as zf:
        info = zf.getinfo(member)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + at
    for i in range(16):
        data[start + i] ^= 0xFF
    dst.write_bytes(bytes(data))
    return dst


def _without(src: Path, dst: Path, prefix: str) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if not info.filename.startswith(prefix):
                zout.writestr(info, zin.read(info.filename))
    return dst


def _with_md(src: Path, dst: Path, edit) -> Path:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            if info.filename == "modelDescription.xml":
                data = edit(data.decode()).encode()
            zout.writestr(info, data)
    return dst


@pytest.fixture(scope="module")
def bad_fmus(project_fmus, tmp_path_factory) -> dict[str, Path]:
    """Broken variants of the plant FMU, by name."""
    d = tmp_path_factory.mktemp("bad_fmus")
    plant = project_fmus["plant"]
    so = "binaries/linux64/FlexibleJointPlant.so"
    data = plant.read_bytes()
    out = {
        "dotdot": _copy_with(plant, d / "dotdot.fmu", f"../../{EVIL}"),
        "inner_dotdot": _copy_with(plant, d / "inner.fmu", f"resources/../../{EVIL}"),
        "absolute": _copy_with(plant, d / "absolute.fmu", f"{d}/{EVIL}"),
        "backslash": _copy_with(plant, d / "backslash.fmu", f"..\\..\\{EVIL}"),
        "drive": _copy_with(plant, d / "drive.fmu", f"C:/{EVIL}"),
        "symlink": _copy_with(plant, d / "symlink.fmu", "resources/link", b"/etc/passwd",
                              attr=stat.S_IFLNK | 0o777),
        "crc_md": _flip(plant, d / "crc_md.fmu", "modelDescription.xml"),
        "crc_binary": _flip(plant, d / "crc_binary.fmu", so, at=4096),
        "no_binary": _without(plant, d / "no_binary.fmu", "binaries/"),
        "fmi1": _with_md(plant, d / "fmi1.fmu",
                         lambda s: s.replace('fmiVersion="2.0"', 'fmiVersion="1.0"')),
        "bad_xml": _with_md(plant, d / "bad_xml.fmu", lambda s: s[: len(s) // 2]),
        "model_exchange": _with_md(plant, d / "me.fmu", lambda s: s.replace(
            "<CoSimulation", "<ModelExchange").replace("</CoSimulation", "</ModelExchange")),
    }
    (d / "truncated.fmu").write_bytes(data[: len(data) // 2])
    (d / "empty.fmu").write_bytes(b"")
    (d / "directory.fmu").mkdir()
    out.update(truncated=d / "truncated.fmu", empty=d / "empty.fmu",
               directory=d / "directory.fmu", missing=d / "missing.fmu")
    return out


REFUSALS = {
    "dotdot": "has a '..' component and could be extracted outside the FMU's folder",
    "inner_dotdot": "has a '..' component",
    "absolute": "has an absolute path",
    "backslash": "has a backslash",
    "drive": "has an absolute path",
    "symlink": "has a symbolic link",
    "crc_md": "is corrupt: entry 'modelDescription.xml' fails its CRC check",
    "crc_binary": "is corrupt: entry 'binaries/linux64/FlexibleJointPlant.so' fails its CRC",
    "no_binary": "has no binary for this platform (binaries/linux64/FlexibleJointPlant.so)",
    "fmi1": "only FMI 2.0 is supported",
    "bad_xml": "has an unreadable model description",
    "model_exchange": "does not support co-simulation",
    "truncated": "is not an FMU (not a zip file)",
    "empty": "is not an FMU (not a zip file)",
    "directory": "not a file",
    "missing": "FMU not found",
}


def _scenario(path: Path, plant: Path, controller: Path, extra: str = "") -> Path:
    path.write_text(f"""
        stop_time = 0.05
        start_time = 0.0
        [fmus.controller]
        path = "{controller}"
        [fmus.plant]
        path = "{plant}"
        [start.controller]
        commissioning_time = 0.0
        settle_time = 0.0
        {extra}
    """.replace("\n        ", "\n"))
    return path


def _one_line_error(capsys, fragment: str) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("nfbc: error: "), err
    assert "Traceback" not in err and fragment in lines[0], err
    return lines[0]


@pytest.mark.parametrize("which", sorted(REFUSALS))
def test_read_model_refuses_broken_and_hostile_fmus(bad_fmus, which):
    with pytest.raises(ScenarioError) as info:
        read_model(bad_fmus[which], "plant", need_binary=True)
    message = str(info.value)
    assert REFUSALS[which] in message and "\n" not in message, message


def test_nfbc_run_refuses_them_before_anything_runs(bad_fmus, project_fmus, tmp_path, capsys):
    """Both engines: the refusal comes from binding, before an FMU is unpacked or loaded; nothing
    lands outside (or inside) the run directory."""
    for which, fragment in REFUSALS.items():
        for engine in ("fmpy", "libcosim"):
            out = tmp_path / f"out_{which}_{engine}"
            sc = _scenario(tmp_path / f"{which}.toml", bad_fmus[which], project_fmus["controller"])
            argv = ["run", str(sc), "--out", str(out), "--quiet", "--no-figures"]
            if engine == "libcosim":
                argv += ["--engine", "libcosim", "--algorithm", "jacobi"]
            assert main(argv) == 2, (which, engine)
            _one_line_error(capsys, fragment)
            assert not out.exists(), (which, engine)
    assert not list(tmp_path.parent.rglob(EVIL)) and not list(Path("/tmp").glob(EVIL))


def test_validate_and_sweep_refuse_them_too(bad_fmus, project_fmus, tmp_path, capsys):
    assert main(["validate", str(bad_fmus["dotdot"])]) == 2
    _one_line_error(capsys, REFUSALS["dotdot"])
    sc = _scenario(tmp_path / "slip.toml", bad_fmus["absolute"], project_fmus["controller"])
    study = tmp_path / "study.toml"
    study.write_text(f'scenario = "{sc}"\n[grid]\n"plant.m_p" = [1.0, 2.0]\n')
    assert main(["sweep", str(study), "--out", str(tmp_path / "study"), "--quiet"]) == 2
    _one_line_error(capsys, REFUSALS["absolute"])
    assert not (tmp_path / "study" / "runs.jsonl").exists()


def test_one_subprocess_end_to_end(bad_fmus, project_fmus, tmp_path):
    """The same through the installed command: exit 2, one line, no traceback."""
    sc = _scenario(tmp_path / "slip.toml", bad_fmus["dotdot"], project_fmus["controller"])
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(sc), "--out",
                           str(tmp_path / "o")], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and REFUSALS["dotdot"] in proc.stderr
    assert not (tmp_path / "o").exists()


def test_fmpy_extract_alone_guards_only_partly(bad_fmus, tmp_path):
    """What FMPy does without our check (why the check is there): absolute names and backslashes
    are refused, '..' entries are not refused but Python's zipfile strips the '..', so they land
    inside the target. libcosim does its own unpacking (docs/reliability.md)."""
    for which in ("absolute", "backslash"):
        with pytest.raises(Exception, match="Illegal path"):
            fmpy.extract(str(bad_fmus[which]), unzipdir=str(tmp_path / which))
    target = tmp_path / "a" / "b"
    target.mkdir(parents=True)
    fmpy.extract(str(bad_fmus["dotdot"]), unzipdir=str(target))
    assert (target / EVIL).is_file() and not list(tmp_path.glob(EVIL))
    assert not (tmp_path / "a" / EVIL).exists()


# ------------------------------------------------------------------------ broken scenario files
SCENARIOS = [
    ("empty.toml", b"", "missing required key 'stop_time'"),
    ("latin1.toml", "description = 'Drehmoment f\xfcr'\nstop_time = 1.0\n".encode("latin-1"),
     "cannot read scenario file"),
    ("nul.toml", b"stop_time = 1.0\x00\n", "invalid TOML"),
    ("binary.toml", bytes(range(256)), "cannot read scenario file"),
    ("nan.toml", b"stop_time = nan\n", "'stop_time' must be finite"),
    ("backwards.toml", b"start_time = 5.0\nstop_time = 1.0\n", "must be after start_time"),
    ("zero_step.toml", b"stop_time = 1.0\nstep = 0.0\n", "'step' must be > 0"),
    ("overflow.toml", b"stop_time = 1e300\nstep = 1e-300\n", "too many steps"),
    ("string_time.toml", b'stop_time = "10"\n', "must be a number"),
    ("inf_start.toml", b"stop_time = 1.0\n[start.plant]\nm_p = inf\n", "must be finite"),
    ("nan_event.toml", b'stop_time = 1.0\n[[events]]\ntime = nan\nset = { "plant.m_p" = 4.0 }\n',
     "must be finite"),
    ("table_fmus.toml", b'stop_time = 1.0\nfmus = "dist/x.fmu"\n', "'fmus' must be a table"),
    ("two_lines.toml", b'stop_time = 1.0\ndescription = "a\\nb"\n', "must be one line"),
]


@pytest.mark.parametrize("name,content,fragment", SCENARIOS, ids=[s[0] for s in SCENARIOS])
def test_broken_scenario_files_exit_2_with_one_line(tmp_path, capsys, name, content, fragment):
    path = tmp_path / name
    path.write_bytes(content)
    assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    _one_line_error(capsys, fragment)
    assert not (tmp_path / "o").exists()


def test_a_directory_is_not_a_scenario_file(tmp_path, capsys):
    (tmp_path / "dir.toml").mkdir()
    assert main(["run", str(tmp_path / "dir.toml"), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "scenario file not found")


def test_relative_fmu_path_that_is_not_built(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text('stop_time = 1.0\n[fmus.plant]\npath = "dist/NoSuchPlant.fmu"\n'
                    '[fmus.controller]\npath = "dist/NoSuchController.fmu"\n')
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    _one_line_error(capsys, "FMU not found")


# ------------------------------------------------------------------------ broken study files
STUDIES = [
    ("latin1.toml", "description = 'f\xfcr'\n".encode("latin-1"), "cannot read study file"),
    ("bad.toml", b"scenario = [\n", "invalid TOML"),
    ("nan.toml", b'scenario = "paper-100s"\n[grid]\n"plant.m_p" = [nan]\n', "must be finite"),
    ("no_scenario_file.toml", b'scenario = "gone/nothing.toml"\n[grid]\n"plant.m_p" = [1.0]\n',
     "scenario file not found"),
    ("overflow.toml", b'scenario = "paper-100s"\nstop_time = 1e308\n[grid]\n"plant.m_p" = [1.0]\n',
     "too many steps"),
]


@pytest.mark.parametrize("name,content,fragment", STUDIES, ids=[s[0] for s in STUDIES])
def test_broken_study_files_exit_2_with_one_line(tmp_path, capsys, name, content, fragment):
    path = tmp_path / name
    path.write_bytes(content)
    assert main(["sweep", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    _one_line_error(capsys, fragment)
    assert not (tmp_path / "o" / "runs.jsonl").exists()
