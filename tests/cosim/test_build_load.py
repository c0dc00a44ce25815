"""What cosim/build.py ships for a fast FMU load: the controller's scipy results for its shipped
configurations (fmu_src/core/discretize.py), exact and served without importing scipy."""
from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg

from cosim.build import LINALG_TABLE
from fmu_src.core.discretize import read_table

ROOT = Path(__file__).resolve().parents[2]

# a short paper-100s (commissioning and the start of tracking, where the smoothing levels are
# computed) in a new process: what it imported, and its result.csv
_RUN = """
import json, sys
from cosim.engine.run import run
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario, with_overrides
sc = with_overrides(load_scenario("paper-100s", root=sys.argv[1]), stop_time=0.2)
outcome, _ = run(bind(sc), sys.argv[2])
noise = sys.modules["_nfbc_controller_fmu__fmu_src.core.noise"]   # the FMU's own copy
print(json.dumps({"status": outcome.status, "message": outcome.message,
                  "scipy": sorted(m for m in sys.modules if m.partition(".")[0] == "scipy"),
                  "noise_gains": noise.noise_gain.cache_info().misses,
                  "levels": len(noise.LEVELS)}))
"""


def _run_in_new_process(root: Path, out: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", _RUN, str(root), str(out)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["status"] == "ok", res["message"]
    return res


@pytest.fixture(scope="module")
def loop_root(project_dist):
    return project_dist("plant", "controller", name="load_project")


def _table_of(fmu: Path, tmp_path: Path) -> dict:
    with zipfile.ZipFile(fmu) as z:
        (tmp_path / "table.npz").write_bytes(z.read(f"resources/{LINALG_TABLE}"))
    return read_table(tmp_path / "table.npz")


def test_the_shipped_table_holds_scipys_results_bit_for_bit(loop_root, tmp_path):
    table = _table_of(loop_root / "dist" / "NeuroFuzzyController.fmu", tmp_path)
    kinds = sorted({name for name, _ in table})
    assert kinds == ["expm", "solve_discrete_lyapunov"]
    for (name, _), (args, result) in table.items():
        again = np.asarray(getattr(scipy.linalg, name)(*args))
        assert again.dtype == result.dtype and again.shape == result.shape
        assert again.tobytes() == result.tobytes(), name


def test_the_controller_fmu_loads_and_tracks_without_scipy_and_as_scipy_would(loop_root,
                                                                             tmp_path):
    with_table = _run_in_new_process(loop_root, tmp_path / "with")
    assert with_table["scipy"] == []
    # the smoothing levels' noise gains (their Lyapunov equations) were computed, from the table
    assert with_table["noise_gains"] == with_table["levels"]
    # the same FMU without its table: scipy computes every result in the FMU, as before
    fmu = loop_root / "dist" / "NeuroFuzzyController.fmu"
    bare = tmp_path / "bare"
    (bare / "dist").mkdir(parents=True)
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(bare / "dist" / fmu.name, "w") as dst:
        for info in src.infolist():
            if info.filename != f"resources/{LINALG_TABLE}":
                dst.writestr(info, src.read(info))
    (bare / "dist" / "FlexibleJointPlant.fmu").write_bytes(
        (loop_root / "dist" / "FlexibleJointPlant.fmu").read_bytes())
    without = _run_in_new_process(bare, tmp_path / "without")
    assert "scipy.linalg" in without["scipy"]
    a = (tmp_path / "with" / "result.csv").read_bytes()
    b = (tmp_path / "without" / "result.csv").read_bytes()
    assert len(a.splitlines()) == 1021          # header, -10 s to 0.2 s
    assert a == b


# ---- bytecode ---------------------------------------------------------------------------------
# Instantiates the controller FMU unpacked in a directory, in a new process: whether the module
# fmu_src/core/errors.py of the FMU ran the bytecode planted for it (a marker it sets) or its
# source, and whether the FMU then initialises.
_INSTANTIATE = """
import json, sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave
md = read_model_description(sys.argv[1])
s = FMU2Slave(guid=md.guid, unzipDirectory=sys.argv[1],
              modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c")
s.instantiate()
s.setupExperiment(startTime=-10.0); s.enterInitializationMode(); s.exitInitializationMode()
s.doStep(-10.0, 0.01)
errors = sys.modules["_nfbc_controller_fmu__fmu_src.core.errors"]
print(json.dumps({"marker": getattr(errors, "_FROM_BYTECODE", False),
                  "file": errors.__file__}))
"""
ERRORS = "fmu_src/core/errors.py"


def _pyc_path(root: Path, rel: str) -> Path:
    import importlib.util

    return Path(importlib.util.cache_from_source(str(root / rel)))


def _instantiate(unpacked: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", _INSTANTIATE, str(unpacked)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_every_packaged_module_ships_checked_bytecode_of_its_own_source(loop_root):
    import importlib.util

    for name in ("NeuroFuzzyController", "FlexibleJointPlant"):
        with zipfile.ZipFile(loop_root / "dist" / f"{name}.fmu") as z:
            names = set(z.namelist())
            entry = "resources/" + z.read("resources/slavemodule.txt").decode().strip() + ".py"
            sources = [n for n in names if n.startswith("resources/") and n.endswith(".py")]
            assert len(sources) > 10
            for src in sources:
                pyc = _pyc_path(Path("/"), src).as_posix()[1:]
                if src == entry:        # imported by the binary: compiled at load (3 kB)
                    assert pyc not in names
                    continue
                data = z.read(pyc)
                assert data[:4] == importlib.util.MAGIC_NUMBER, pyc
                assert int.from_bytes(data[4:8], "little") == 0b11, pyc      # checked hash
                assert data[8:16] == importlib.util.source_hash(z.read(src)), pyc


def test_the_fmu_runs_its_bytecode_and_falls_back_to_its_source(loop_root, tmp_path):
    import importlib.util
    import marshal

    unpacked = tmp_path / "fmu"
    with zipfile.ZipFile(loop_root / "dist" / "NeuroFuzzyController.fmu") as z:
        z.extractall(unpacked)
    resources = unpacked / "resources"
    source = (resources / ERRORS).read_bytes()
    pyc = _pyc_path(resources, ERRORS)
    # bytecode of a marked variant, under the header (hash) of the shipped source: run if found
    code = compile(source + b"\n_FROM_BYTECODE = True\n", ERRORS, "exec", dont_inherit=True)
    header = importlib.util.MAGIC_NUMBER + (0b11).to_bytes(4, "little")
    planted = header + importlib.util.source_hash(source) + marshal.dumps(code)
    pyc.write_bytes(planted)
    res = _instantiate(unpacked)
    assert res["marker"] is True and res["file"] == str(resources / ERRORS)
    # unreadable bytecode (valid header, corrupt body): the source
    pyc.write_bytes(header + importlib.util.source_hash(source) + b"\xff" * 64)
    assert _instantiate(unpacked)["marker"] is False
    # the source edited after unpacking: its hash no longer matches, the source runs
    pyc.write_bytes(planted)
    (resources / ERRORS).write_bytes(source + b"\n# edited\n")
    assert _instantiate(unpacked)["marker"] is False
    # bytecode of another Python (another magic number): the source
    (resources / ERRORS).write_bytes(source)
    pyc.write_bytes(b"\x00\x00\r\n" + planted[4:])
    assert _instantiate(unpacked)["marker"] is False
    # missing: the source
    pyc.unlink(missing_ok=True)
    assert _instantiate(unpacked)["marker"] is False
