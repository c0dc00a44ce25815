"""The plant FMUs ship their compiled RK4 steps (plant_model/_plant.so, built by cosim/build.py) and use
them in a process that can neither compile nor cache anything; an FMU built without a compiler runs
the Python steps and is still valid. Either way the results are the Python reference's bits."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy.validation import validate_fmu

from cosim.build import FMU_SPECS, build_fmu
from plant_model import dc_motor_arm, flexible_joint

REPO = Path(__file__).resolve().parents[2]

# Runs one plant FMU for 200 steps of a moving input through FMPy; reports the final state and
# whether the shipped library was mapped into the process (Linux: /proc/self/maps).
_DRIVER = r"""
import json, math, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
fmu, n_x = sys.argv[1], int(sys.argv[2])
md = read_model_description(fmu)
vr = {v.name: v.valueReference for v in md.modelVariables}
s = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu),
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")
s.instantiate()
s.setupExperiment(startTime=0.0)
s.enterInitializationMode()
s.exitInitializationMode()
for k in range(200):
    s.setReal([vr["u"]], [2.0 * math.sin(0.05 * k)])
    s.doStep(0.01 * k, 0.01)
x = s.getReal([vr[f"x[{i}]"] for i in range(1, n_x + 1)])
try:
    maps = open("/proc/self/maps").read()
except OSError:
    maps = None
libs = [line.split()[-1] for line in (maps or "").splitlines() if line.endswith(".so")]
print(json.dumps({"x": x, "maps": maps is not None,
                  "shipped": any(p.endswith("resources/plant_model/_plant.so") for p in libs),
                  "any_plant_library": any("_plant" in p.rsplit("/", 1)[-1] for p in libs)}))
s.terminate()
s.fmi2FreeInstance(s.component)
"""


def _reference(module, params, n_x: int, substeps: int) -> list[float]:
    x = np.full(n_x, 0.01)
    for k in range(200):
        x = module.step_python(x, 2.0 * np.sin(0.05 * k), 0.01, params, substeps)
    return x.tolist()


def _drive(fmu: Path, n_x: int, tmp_path: Path) -> dict:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")  # XDG_CACHE_HOME/nfbc cannot be created (even by root)
    env = {**os.environ, "CC": str(tmp_path / "no-such-cc"), "XDG_CACHE_HOME": str(blocker)}
    env.pop("NFBC_KERNEL", None)
    out = subprocess.run([sys.executable, "-c", _DRIVER, str(fmu), str(n_x)], env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("name,module,n_x,substeps", [
    ("plant", flexible_joint, 4, 20), ("dc_motor", dc_motor_arm, 3, 10)])
def test_shipped_library_runs_without_compiler_or_cache(project_builds, tmp_path, name, module,
                                                        n_x, substeps):
    fmu = project_builds.dist(tmp_path / "dist", (name,))[name]
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
    assert "resources/fmu_src/native.py" in names
    if "resources/plant_model/_plant.so" not in names:
        pytest.skip("built without a C compiler: no compiled plant steps shipped")
    got = _drive(fmu, n_x, tmp_path)
    if got["maps"]:
        assert got["shipped"], "the FMU did not load its shipped plant_model/_plant.so"
    params = (flexible_joint.FlexibleJointParams() if n_x == 4 else dc_motor_arm.DcMotorArmParams())
    assert got["x"] == _reference(module, params, n_x, substeps)


def test_exact_model_fmu_bundles_the_loader_and_the_plant_library(project_builds):
    fmu = project_builds.fmu("exact")
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
    assert {"resources/fmu_src/native.py", "resources/plant_model/_plant.c"} <= names


def test_build_without_compiler_prints_a_note_and_the_fmu_runs_python(tmp_path, capsys,
                                                                       monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("NFBC_KERNEL", "1")
    fmu = build_fmu("plant", tmp_path / "dist")
    assert "compiled plant steps skipped" in capsys.readouterr().out
    with zipfile.ZipFile(fmu) as z:
        assert "resources/plant_model/_plant.so" not in z.namelist()
    assert validate_fmu(str(fmu)) == []
    got = _drive(fmu, 4, tmp_path)
    if got["maps"]:
        assert not got["any_plant_library"]  # nothing shipped, nothing compiled: the Python steps
    assert got["x"] == _reference(flexible_joint, flexible_joint.FlexibleJointParams(), 4, 20)


def test_plant_specs_bundle_the_loader():
    for name in ("plant", "dc_motor"):
        assert "fmu_src/native.py" in FMU_SPECS[name].sources
