"""The controller FMU ships its compiled kernel (fmu_src/core/_kernel.so, built by cosim/build.py) and
uses it in a process that can neither compile nor cache anything; with ``NFBC_KERNEL=0`` the same FMU
runs its numpy path. The closed loop through the two FMUs gives the same trajectory both ways (to the
1e-12 rad of the regression test on the recorded trajectories)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]

# paper-100s from the two FMUs, tracking until t = 3 s (1300 steps, commissioning included); prints
# y and whether the shipped kernel was mapped into the process (Linux: /proc/self/maps).
_DRIVER = r"""
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[3])
from cosim.engine.run import run
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario
from cosim.engine.recorder import read_result
text = Path(sys.argv[3], "cosim", "scenarios", "paper-100s.toml").read_text()
text = text.replace('"dist/NeuroFuzzyController.fmu"', repr(sys.argv[1]).replace("'", '"'))
text = text.replace('"dist/FlexibleJointPlant.fmu"', repr(sys.argv[2]).replace("'", '"'))
text = text.replace("stop_time = 100.0", "stop_time = 3.0")
d = Path(tempfile.mkdtemp())
(d / "s.toml").write_text(text)
outcome, _ = run(bind(load_scenario(str(d / "s.toml"))), d / "run", engine="fmpy")
y = read_result(d / "run" / "result.csv")["y"].tolist()
try:
    maps = open("/proc/self/maps").read()
except OSError:
    maps = None
libs = [line.split()[-1] for line in (maps or "").splitlines() if line.endswith(".so")]
print(json.dumps({"status": outcome.status, "y": y, "maps": maps is not None,
                  "shipped": any(p.endswith("resources/fmu_src/core/_kernel.so") for p in libs),
                  "any_kernel": any("_kernel" in p.rsplit("/", 1)[-1] for p in libs)}))
"""


def _closed_loop(fmus, tmp_path: Path, kernel: str) -> dict:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("")  # XDG_CACHE_HOME/nfbc cannot be created (even by root)
    env = {**os.environ, "CC": str(tmp_path / "no-such-cc"), "XDG_CACHE_HOME": str(blocker),
           "NFBC_KERNEL": kernel}
    out = subprocess.run([sys.executable, "-c", _DRIVER, str(fmus["controller"]), str(fmus["plant"]),
                          str(REPO)], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_controller_fmu_kernel_and_numpy_path_give_the_same_closed_loop(fmus, controller_fmu,
                                                                         tmp_path):
    with zipfile.ZipFile(controller_fmu) as z:
        if "resources/fmu_src/core/_kernel.so" not in z.namelist():
            pytest.skip("built without a C compiler: no compiled kernel shipped")
    fast = _closed_loop(fmus, tmp_path, "1")
    ref = _closed_loop(fmus, tmp_path, "0")
    assert fast["status"] == ref["status"] == "ok"
    if fast["maps"]:
        assert fast["shipped"], "the FMU did not load its shipped fmu_src/core/_kernel.so"
        assert not ref["any_kernel"], "NFBC_KERNEL=0 still loaded a kernel"
    y, y_ref = np.array(fast["y"]), np.array(ref["y"])
    assert len(y) == len(y_ref) == 1300
    assert np.max(np.abs(y - y_ref)) <= 1e-12
    assert np.max(np.abs(y)) > 0.1            # the loop moved: tracking had begun
