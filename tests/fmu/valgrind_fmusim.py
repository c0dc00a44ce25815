"""``make valgrind``: memcheck on the reference importer fmusim running the plant FMU.

Builds the plant FMU into a temporary directory, runs ``valgrind --error-exitcode=1`` on
``fmusim`` (clean environment, 0.2 s of simulated time: the FMU binary's whole life cycle and the
Python runtime it starts) with the suppressions of ``tests/fmu/valgrind.supp`` (each justified
there; none for the project's code), and checks the result file. Exit status 0: no error; 1:
valgrind reported an error or the run failed. fmusim is looked for as tests/fmu/test_c_importers.py
does; with fmusim or valgrind missing this prints why and exits 0, unless
``NFBC_REQUIRE_FMI_TOOLS=1`` (.ci/run), which makes it a failure.
"""
from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
SUPPRESSIONS = Path(__file__).with_name("valgrind.supp")
STOP_TIME = 0.2


def _missing(what: str) -> int:
    required = os.environ.get("NFBC_REQUIRE_FMI_TOOLS") == "1"
    print(f"make valgrind: {what}; {'failing (NFBC_REQUIRE_FMI_TOOLS=1)' if required else 'skipped'}")
    return 1 if required else 0


def main() -> int:
    from cosim.build import build_fmus

    tools = Path(os.environ.get("NFBC_FMI_TOOLS") or REPO.parent / "shared" / "tools" / "bin")
    fmusim = tools / "fmusim"
    if not os.access(fmusim, os.X_OK):
        return _missing(f"fmusim not found in {tools} (set NFBC_FMI_TOOLS)")
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        return _missing("valgrind is not installed")
    with tempfile.TemporaryDirectory(prefix="nfbc_valgrind_") as tmp:
        work = Path(tmp)
        plant = build_fmus(work / "dist", ("plant",), package=False)["plant"]
        out, log = work / "out.csv", work / "valgrind.log"
        env = {"HOME": os.environ.get("HOME", "/"), "PATH": os.environ.get("PATH", "/usr/bin:/bin")}
        cmd = [valgrind, "--error-exitcode=1", f"--suppressions={SUPPRESSIONS}", "--num-callers=40",
               f"--log-file={log}", str(fmusim), "--interface-type", "cs", "--output-interval",
               "0.01", "--stop-time", repr(STOP_TIME), "--output-file", str(out), str(plant)]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=work, timeout=900)
        text = log.read_text(errors="replace") if log.exists() else ""
        summary = next((ln.split("== ", 1)[-1] for ln in text.splitlines()
                        if "ERROR SUMMARY" in ln), "no summary")
        print(f"make valgrind: fmusim on {plant.name}, {STOP_TIME} s: {summary}")
        if proc.returncode != 0:
            print(text[-20000:] or proc.stdout[-3000:] + proc.stderr[-3000:])
            return 1
        rows = [line.split(",") for line in out.read_text().splitlines()[1:]]
        if len(rows) < round(STOP_TIME / 0.01) or not all(math.isfinite(float(v))
                                                         for r in rows for v in r):
            print(f"make valgrind: the result file has {len(rows)} rows or non-finite values")
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
