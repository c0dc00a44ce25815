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
print(json.dumps({"status": outcome.status, "message": outcome.message,
                  "scipy": sorted(m for m in sys.modules if m.partition(".")[0] == "scipy")}))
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
