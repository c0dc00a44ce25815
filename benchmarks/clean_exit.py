"""Clean process exit, measured: each C importer (fmusim, fmuCheck) on every FMU ``nfbc build``
writes, and a plain FMPy script running the controller against the plant, N times each (default
20), in fresh processes with a clean environment. A run is clean when the process exits with status
0 and prints no sign of heap corruption (``corrupted``, ``double free``, ``Aborted``).

    python benchmarks/clean_exit.py [--runs 20] [--dist DIR]

Without ``--dist`` the FMUs are built into a temporary directory. The importers are looked for in
``$NFBC_FMI_TOOLS``, else ``../shared/tools/bin``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
BAD = ("corrupted", "double free", "Aborted", "Segmentation", "free(): ")

FMPY_SCRIPT = r'''
import sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
fmus = {}
for name, path in (("controller", sys.argv[1]), ("plant", sys.argv[2])):
    md = read_model_description(path)
    f = FMU2Slave(guid=md.guid, unzipDirectory=extract(path),
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    f.instantiate()
    f.setupExperiment(startTime=-10.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    fmus[name] = (f, {v.name: v.valueReference for v in md.modelVariables})
(c, cv), (p, pv) = fmus["controller"], fmus["plant"]
y = p.getReal([pv["y"]])[0]
for k in range(300):
    c.setReal([cv["y"]], [y]); c.doStep(-10.0 + 0.01 * k, 0.01)
    p.setReal([pv["u"]], c.getReal([cv["u"]])); p.doStep(-10.0 + 0.01 * k, 0.01)
    y = p.getReal([pv["y"]])[0]
for f, _ in fmus.values():
    f.terminate(); f.freeInstance()
print("y", y)
'''


def clean_env() -> dict[str, str]:
    return {"HOME": os.environ.get("HOME", "/"), "PATH": os.environ.get("PATH", "/usr/bin:/bin")}


def count(cmd, runs, cwd, env=None) -> tuple[int, list[str]]:
    clean, failures = 0, []
    for _ in range(runs):
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, env=env or clean_env(),
                           timeout=600)
        text = p.stdout + p.stderr
        if p.returncode == 0 and not any(b in text for b in BAD):
            clean += 1
        else:
            failures.append(f"status {p.returncode}: {text.strip().splitlines()[-1:]}")
    return clean, failures


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--dist", default=None, help="directory of built FMUs (default: build them)")
    args = ap.parse_args(argv)
    tools = Path(os.environ.get("NFBC_FMI_TOOLS") or REPO.parent / "shared" / "tools" / "bin")
    with tempfile.TemporaryDirectory(prefix="nfbc_exit_") as tmp:
        work = Path(tmp)
        if args.dist:
            dist = Path(args.dist)
        else:
            from cosim.build import FMU_SPECS, build_fmus
            dist = work / "dist"
            build_fmus(dist, tuple(FMU_SPECS))
        fmus = sorted(dist.glob("*.fmu"))
        rows = []
        for fmu in fmus:
            for name, cmd in (
                    ("fmusim", [str(tools / "fmusim"), "--interface-type", "cs",
                                "--output-interval", "0.01", "--stop-time", "1", "--output-file",
                                "out.csv", str(fmu)]),
                    ("fmuCheck", [str(tools / "fmuCheck.linux64"), "-k", "cs", "-h", "0.01",
                                  "-s", "1", "-o", "out.csv", "-e", "check.log", str(fmu)])):
                clean, failures = count(cmd, args.runs, work)
                rows.append((name, fmu.name, clean, failures))
                print(f"{name:<9} {fmu.name:<28} clean {clean}/{args.runs}"
                      + (f"  {failures[:2]}" if failures else ""), flush=True)
        script = work / "fmpy_loop.py"
        script.write_text(FMPY_SCRIPT)
        clean, failures = count([sys.executable, str(script),
                                 str(dist / "NeuroFuzzyController.fmu"),
                                 str(dist / "FlexibleJointPlant.fmu")], args.runs, work,
                                env={**os.environ})
        rows.append(("FMPy", "controller + plant script", clean, failures))
        print(f"{'FMPy':<9} {'controller + plant script':<28} clean {clean}/{args.runs}"
              + (f"  {failures[:2]}" if failures else ""), flush=True)
    total = sum(r[2] for r in rows)
    print(f"total: {total}/{len(rows) * args.runs} clean exits")
    return 0 if total == len(rows) * args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
