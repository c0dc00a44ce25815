"""The FMUs under a plain C host (tests/fmu/c_host.c), started with a clean environment (``env -i
HOME PATH``): no LD_PRELOAD, no PYTHONHOME/PYTHONPATH, nothing called but FMI functions. The FMU's
own binary (fmu_src/fmi2_python.c) finds and starts the Python recorded in resources/python.cfg.

* 10 cycles of load, instantiate, run, free, unload in one process (a tool's second run), each
  giving the in-process model's numbers to the last bit;
* the controller and the plant in one C process in a closed loop, equal to the same loop run
  through FMPy;
* an interpreter that cannot be used: fmi2Instantiate returns NULL with one log line saying what
  is missing and how to fix it;
* the binary links no Python symbol, and compiles without a warning;
* the same C host and binary built with AddressSanitizer and UndefinedBehaviorSanitizer.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi2 import FMU2Slave

from cosim.fmi_binary import SOURCE, BinaryError, compile_binary
from fmu_src.core.config_file import default_config
from fmu_src.core.stack import Controller
from plant_model.flexible_joint import FlexibleJointParams, step

N_STEPS = 100
CYCLES = 10
T = 0.01
LOOP_STEPS = 300
HOST_SOURCE = Path(__file__).with_name("c_host.c")
SANITIZE = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer",
            "-fno-sanitize-recover=undefined")


def clean_env(**extra) -> dict[str, str]:
    """What a user's C tool sees: HOME and PATH only (as ``env -i HOME="$HOME" PATH="$PATH"``)."""
    return {"HOME": os.environ.get("HOME", "/"), "PATH": os.environ.get("PATH", "/usr/bin:/bin"),
            **extra}


def compile_host(out: Path, flags=()) -> Path:
    compiler = shutil.which(os.environ.get("CC") or "cc")
    if compiler is None:
        pytest.skip("no C compiler (cc)")
    subprocess.run([compiler, "-std=c11", "-Wall", "-Wextra", "-O1", "-g", *flags, "-o", str(out),
                    str(HOST_SOURCE), "-ldl"], check=True, capture_output=True, text=True)
    return out


@pytest.fixture(scope="module")
def c_host(tmp_path_factory) -> Path:
    return compile_host(tmp_path_factory.mktemp("c_host") / "host")


def binary_of(unzipped, which) -> Path:
    directory, md = unzipped[which]
    return Path(directory, "binaries", "linux64", md.coSimulation.modelIdentifier + ".so")


def fmu_args(unzipped, which) -> list[str]:
    directory, md = unzipped[which]
    return [str(binary_of(unzipped, which)), Path(directory, "resources").as_uri(), md.guid]


def vr(unzipped, which, name) -> str:
    return str({v.name: v.valueReference for v in unzipped[which][1].modelVariables}[name])


def run_cycles(exe, unzipped, which, input_name, value, output_name, env, n=N_STEPS,
               cycles=CYCLES, binary=None):
    args = fmu_args(unzipped, which)
    if binary is not None:
        args[0] = str(binary)
    return subprocess.run(
        [str(exe), "cycles", *args, vr(unzipped, which, input_name), repr(value),
         vr(unzipped, which, output_name), str(n), repr(T), str(cycles)],
        capture_output=True, text=True, timeout=600, env=env)


def cycle_values(stdout: str) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for m in re.finditer(r"^cycle (\d+) step \d+ (\S+)$", stdout, re.M):
        out.setdefault(int(m.group(1)), []).append(float(m.group(2)))
    return out


def expected_plant_y(u):
    x, out, p = np.full(4, 0.01), [], FlexibleJointParams()
    for _ in range(N_STEPS):
        x = step(x, u, T, p, 20)
        out.append(x[0])
    return out


def expected_controller_u(y):
    ctrl = Controller(default_config())
    state = ctrl.initial_state()
    return [ctrl.step(state, y) for _ in range(N_STEPS)]


CASES = {
    "plant": ("u", 0.5, "y", expected_plant_y),
    "controller": ("y", 0.01, "u", expected_controller_u),
}


@pytest.mark.parametrize("which", sorted(CASES))
def test_ten_cycles_in_one_c_process_with_nothing_set(c_host, unzipped, which):
    input_name, value, output_name, expected = CASES[which]
    result = run_cycles(c_host, unzipped, which, input_name, value, output_name, clean_env())
    output = result.stdout + result.stderr
    assert result.returncode == 0 and output.rstrip().endswith("done"), output[-3000:]
    values = cycle_values(result.stdout)
    assert sorted(values) == list(range(1, CYCLES + 1))
    want = expected(value)
    for cycle, got in values.items():
        assert got == want, cycle                 # printed with 17 digits: the same doubles
    assert "log " not in result.stdout            # nothing to report
    assert result.stdout.count(" sigint default") == CYCLES   # Ctrl-C still stops the tool


def fmpy_loop(unzipped, n=LOOP_STEPS, t0=-10.0):
    """The C host's loop, through FMPy in this process."""
    fmus = {}
    for which in ("controller", "plant"):
        directory, md = unzipped[which]
        f = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName=which)
        f.instantiate()
        f.setupExperiment(startTime=t0)
        f.enterInitializationMode()
        f.exitInitializationMode()
        fmus[which] = (f, {v.name: v.valueReference for v in md.modelVariables})
    (c, cv), (p, pv) = fmus["controller"], fmus["plant"]
    rows = []
    y = p.getReal([pv["y"]])[0]
    for k in range(n):
        t = t0 + k * T
        c.setReal([cv["y"]], [y])
        c.doStep(t, T)
        u = c.getReal([cv["u"]])[0]
        p.setReal([pv["u"]], [u])
        p.doStep(t, T)
        y = p.getReal([pv["y"]])[0]
        rows.append((y, u))
    for f, _ in fmus.values():
        f.terminate()
        f.freeInstance()
    return rows


def test_closed_loop_in_one_c_process_gives_fmpys_numbers(c_host, unzipped):
    result = subprocess.run(
        [str(c_host), "loop", *fmu_args(unzipped, "controller"), vr(unzipped, "controller", "y"),
         vr(unzipped, "controller", "u"), *fmu_args(unzipped, "plant"),
         vr(unzipped, "plant", "u"), vr(unzipped, "plant", "y"), str(LOOP_STEPS), repr(T),
         "-10.0"], capture_output=True, text=True, timeout=600, env=clean_env())
    assert result.returncode == 0 and result.stdout.rstrip().endswith("done"), \
        (result.stdout + result.stderr)[-3000:]
    rows = [(float(a), float(b)) for a, b in
            re.findall(r"^step \d+ y (\S+) u (\S+)$", result.stdout, re.M)]
    assert len(rows) == LOOP_STEPS
    assert rows == fmpy_loop(unzipped)
    assert any(u != 0.0 for _, u in rows)         # the controller acted (commissioning excitation)


def _bad_config(tmp_path, **override) -> Path:
    from cosim.fmi_binary import config_text, probe

    interp = probe()
    fields = {"version": interp.version, "executable": interp.executable,
              "libpython": interp.libpython, "home": interp.home, "site": interp.site}
    fields.update(override)
    lines = [f"{k} = {v}" for k, v in fields.items() if k != "site"]
    lines += [f"site = {d}" for d in fields["site"]]
    path = tmp_path / "python.cfg"
    path.write_text("\n".join(lines) + "\n")
    assert config_text(interp)                    # the recorded form parses the same keys
    return path


def _not_python() -> str:
    import ctypes.util

    name = ctypes.util.find_library("m")
    if name is None:
        pytest.skip("no libm to stand in for a library that is not libpython")
    return name


@pytest.mark.parametrize("case,fragments", [
    ("no libpython", ["cannot load libpython /nonexistent/libpython3.so",
                      "nfbc fmu-python FMU --python"]),
    ("not a libpython", ["the Python runtime has no symbol Py_IsInitialized"]),
    ("no numpy", ["cannot import numpy", "-m pip install numpy", "nfbc fmu-python FMU --python"]),
])
def test_unusable_interpreter_gives_one_line_and_no_instance(c_host, unzipped, tmp_path, case,
                                                             fragments):
    override = {"no libpython": {"libpython": "/nonexistent/libpython3.so"},
                "not a libpython": {"libpython": _not_python() if case == "not a libpython"
                                    else ""},
                "no numpy": {"site": ()}}[case]   # no site-packages: the standard library only
    cfg = _bad_config(tmp_path, **override)
    result = run_cycles(c_host, unzipped, "plant", "u", 0.0, "y",
                        clean_env(NFBC_FMU_PYTHON=str(cfg)), n=1, cycles=1)
    assert result.returncode == 4 and "fmi2Instantiate failed" in result.stdout, result.stdout
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith("log ")]
    assert len(lines) == 1, result.stdout
    assert "status=3" in lines[0] and "FlexibleJointPlant" in lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert str(cfg) in lines[0]                   # which file said so


def test_binary_links_no_python_symbol_and_compiles_without_warnings(unzipped, tmp_path):
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no nm")
    for which in unzipped:
        undefined = subprocess.run([nm, "-D", "--undefined-only", str(binary_of(unzipped, which))],
                                   capture_output=True, text=True, check=True).stdout
        assert not re.search(r"\bPy|_Py", undefined), undefined
    try:
        compile_binary(tmp_path / "strict.so", extra_flags=("-Werror",))
    except BinaryError as exc:
        if "no C compiler" in str(exc):
            pytest.skip(str(exc))
        raise
    assert SOURCE.is_file()


def test_sanitizer_build_of_host_and_binary(unzipped, tmp_path):
    """ASan + UBSan over the binary's code paths: 3 cycles of each FMU and the closed loop.
    (Leak checking is off: the Python runtime is deliberately never finalised.)"""
    try:
        host = compile_host(tmp_path / "host_asan", SANITIZE)
        binaries = {w: compile_binary(tmp_path / w / (unzipped[w][1].coSimulation.modelIdentifier
                                                      + ".so"), extra_flags=SANITIZE)
                    for w in ("plant", "controller")}
    except (subprocess.CalledProcessError, BinaryError) as exc:
        pytest.skip(f"no sanitizer toolchain: {exc}")
    env = clean_env(ASAN_OPTIONS="detect_leaks=0:abort_on_error=0:exitcode=99",
                    UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1:exitcode=98")
    for which in ("plant", "controller"):
        input_name, value, output_name, expected = CASES[which]
        result = run_cycles(host, unzipped, which, input_name, value, output_name, env,
                            n=20, cycles=3, binary=binaries[which])
        report = result.stdout[-2000:] + result.stderr[-4000:]
        assert result.returncode == 0 and "ERROR: AddressSanitizer" not in result.stderr \
            and "runtime error" not in result.stderr, report
        assert all(v == expected(value)[:20] for v in cycle_values(result.stdout).values())


def _unpack(fmu: Path, where: Path):
    from fmpy import extract, read_model_description

    return Path(extract(str(fmu), unzipdir=str(where))), read_model_description(str(fmu))


def test_nfbc_fmu_python_repoints_and_refuses_an_interpreter_without_numpy(c_host, fmus,
                                                                          tmp_path, capsys):
    """``nfbc fmu-python``: a bare virtual environment (no numpy) is refused; with
    --allow-missing the FMU is pointed at it and a C host gets the one-line reason; pointed back
    (and through ``--write`` + NFBC_FMU_PYTHON) it runs again."""
    import sys
    import zipfile

    from cosim.cli import main
    from cosim.fmi_binary import CONFIG_NAME, read_config

    fmu = tmp_path / "FlexibleJointPlant.fmu"
    shutil.copy2(fmus["plant"], fmu)
    bare = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(bare)], check=True)
    assert main(["fmu-python", str(fmu), "--python", str(bare / "bin" / "python")]) == 2
    assert "cannot import numpy" in capsys.readouterr().err
    assert main(["fmu-python", str(fmu), "--python", str(bare / "bin" / "python"),
                 "--allow-missing"]) == 0
    with zipfile.ZipFile(fmu) as z:
        cfg = read_config(z.read(f"resources/{CONFIG_NAME}").decode())
    assert cfg["executable"] == [str(bare / "bin" / "python")]

    def run(env, name):
        unzipped = {"plant": _unpack(fmu, tmp_path / name)}
        return run_cycles(c_host, unzipped, "plant", "u", 0.5, "y", env, n=3, cycles=1)

    result = run(clean_env(), "bare")
    lines = [ln for ln in result.stdout.splitlines() if ln.startswith("log ")]
    assert result.returncode == 4 and len(lines) == 1 and "cannot import numpy" in lines[0], \
        result.stdout
    written = tmp_path / "this-python.cfg"                  # the override, FMU left as it is
    assert main(["fmu-python", "--write", str(written), "--python", sys.executable]) == 0
    result = run(clean_env(NFBC_FMU_PYTHON=str(written)), "override")
    assert result.returncode == 0 and cycle_values(result.stdout)[1] == expected_plant_y(0.5)[:3]
    assert main(["fmu-python", str(fmu), "--python", sys.executable]) == 0   # and back
    result = run(clean_env(), "back")
    assert result.returncode == 0 and cycle_values(result.stdout)[1] == expected_plant_y(0.5)[:3]
    assert main(["fmu-python", str(fmu), "--show"]) == 0
    assert f"executable = {sys.executable}" in capsys.readouterr().out
