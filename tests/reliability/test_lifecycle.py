"""Lifecycle: many instantiate/free cycles and FMU-state round trips in one process without growing
memory; the recorder keeps rows on disk, not in memory (the 1-h run is benchmarks/long_run.py).

FMU state through FMPy (get/set/serialize, reset, into another instance) is tested bit for bit in
tests/fmu/test_controller_fmu.py; libcosimpy 0.0.6 has no state API at all (CosimExecution offers
no save/restore or reset, libcosimc exports no state function), see docs/reliability.md."""
from __future__ import annotations

import gc
import json
import math
import subprocess
import sys
import textwrap
import tracemalloc

import numpy as np
import pytest

from cosim.engine.recorder import CsvRecorder, read_result

from nfbc_testing.instances import FMI2_DISCARD, finite

CYCLES = r"""
import gc, json, sys
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave

directory, n = sys.argv[1], int(sys.argv[2])
md = read_model_description(directory)
vr = {v.name: v.valueReference for v in md.modelVariables}

def rss_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20

out = {"rss": {}, "u": []}
for i in range(1, n + 1):
    # the master's whole lifecycle: load, instantiate, initialise, step, terminate, free, unload
    f = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="c%d" % i)
    f.instantiate()
    f.setupExperiment(startTime=0.0)
    f.enterInitializationMode()
    f.exitInitializationMode()
    for k in range(10):
        f.setReal([vr["y"]], [0.01 * k])
        f.doStep(k * 0.01, 0.01)
    out["u"].append(f.getReal([vr["u"]])[0])
    f.terminate()
    f.fmi2FreeInstance(f.component)
    f.freeLibrary()                            # nothing special before unloading
    if i in (1, 10, 50, 100, n):
        gc.collect()
        out["rss"][i] = rss_mb()
out["alive"] = sum(type(o).__name__ == "NeuroFuzzyController" for o in gc.get_objects())
print(json.dumps(out))
"""


def test_100_instantiate_free_cycles_keep_rss_flat(unpacked, tmp_path):
    directory, _md = unpacked["controller"]
    script = tmp_path / "cycles.py"
    script.write_text(CYCLES)
    proc = subprocess.run([sys.executable, str(script), directory, "100"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    rss = {int(k): v for k, v in out["rss"].items()}
    print(f"RSS after cycle 1/10/50/100: {rss[1]:.1f} / {rss[10]:.1f} / {rss[50]:.1f} / "
          f"{rss[100]:.1f} MB")
    assert rss[100] - rss[10] < 5.0, rss             # measured: +1.7 to +3.1 MB (docs/reliability.md)
    assert out["alive"] == 0                          # every slave object was released
    assert len(set(out["u"])) == 1 and math.isfinite(out["u"][0])   # every cycle the same


def test_state_round_trips_and_resets_do_not_accumulate(instantiate):
    """60 get/serialize/deserialize/set/free state cycles and 10 resets on one instance: the
    trajectory after them equals an untouched one, and Python memory stays put."""
    inst = instantiate("controller")
    quick = {"commissioning_time": 0.0, "settle_time": 0.0}
    inst.initialize(values=quick)
    fresh = instantiate("controller", name="fresh")
    fresh.initialize(values=quick)

    def steps(i, n, k0=0):
        us = []
        for k in range(k0, k0 + n):
            i.set(y=0.02 * math.sin(0.1 * k))
            i.call("doStep", k * 0.01, 0.01)
            us.append(i.get("u")[0])
        return us

    steps(inst, 5)
    tracemalloc.start()
    try:
        # warm up caches before measuring: the first cycles of a fresh process allocate for good
        # (150 B per cycle over the first 60 after 3 warm-up cycles, decaying to 20 B: measured
        # the same before and after the compiled step), which once took a full-suite run past the
        # bound below after only 3 warm-up cycles
        for _ in range(30):
            s = inst.call("getFMUstate")
            inst.call("setFMUstate", inst.call("deSerializeFMUstate",
                                               inst.call("serializeFMUstate", s)))
            inst.call("freeFMUstate", s)
        # two windows of 60 cycles: a leak grows in both; a one-off allocation elsewhere in the
        # process (a cache filled the first time some path runs: seen once in a full-suite run,
        # 33 KB) in one of them only
        growth, sites = [], []
        for _ in range(2):
            gc.collect()
            snap = tracemalloc.take_snapshot()
            before = tracemalloc.get_traced_memory()[0]
            for _ in range(60):
                s = inst.call("getFMUstate")
                blob = inst.call("serializeFMUstate", s)
                r = inst.call("deSerializeFMUstate", blob)
                inst.call("setFMUstate", r)
                inst.call("freeFMUstate", s)
                inst.call("freeFMUstate", r)
            gc.collect()
            growth.append(tracemalloc.get_traced_memory()[0] - before)
            sites.append(tracemalloc.take_snapshot().compare_to(snap, "lineno")[:3])
    finally:
        tracemalloc.stop()
    # measured alone: 25.8 KB in the first window (one-off), 3.7 KB in the second (60 B per cycle)
    assert min(growth) < 32 * 1024, (growth, sites)
    assert steps(inst, 20, 5) == _replay(fresh, 5, 20)   # as if nothing had happened

    for _ in range(10):
        inst.call("reset")
        inst.initialize(values=quick)
    other = instantiate("controller", name="other")
    other.initialize(values=quick)
    assert steps(inst, 30) == steps(other, 30)


def _replay(inst, k0, n):
    """``inst`` (fresh, initialised) stepped to k0 first, then n steps: its u sequence."""
    us = []
    for k in range(k0 + n):
        inst.set(y=0.02 * math.sin(0.1 * k))
        inst.call("doStep", k * 0.01, 0.01)
        if k >= k0:
            us.append(inst.get("u")[0])
    return us


def test_reset_after_a_discarded_step_gives_a_working_instance(instantiate):
    inst = instantiate("controller")
    inst.initialize(values={"commissioning_time": 0.0, "settle_time": 0.0})
    inst.set(y=math.nan)
    with pytest.raises(Exception) as info:
        inst.call("doStep", 0.0, 0.01)
    assert getattr(info.value, "status", None) == FMI2_DISCARD
    inst.call("reset")
    inst.initialize(values={"commissioning_time": 0.0, "settle_time": 0.0})
    inst.set(y=0.0)
    inst.call("doStep", 0.0, 0.01)
    assert finite(inst.get("u"))


@pytest.mark.parametrize("keep", [(), ("time", "y")], ids=["nothing", "two_columns"])
def test_recorder_memory_does_not_grow_with_the_rows(tmp_path, keep):
    """5,000 rows of 30 columns: what stays in memory is the kept columns (8 B per value), not
    the rows; every column reads back exactly."""
    cols = ["y", *[f"c{j}" for j in range(29)]]
    rng = np.random.default_rng(1)
    data = rng.standard_normal((5_000, 30))
    data[5, 3] = math.nan
    tracemalloc.start()
    try:
        rec = CsvRecorder(tmp_path, cols, keep=keep)
        base = tracemalloc.get_traced_memory()[0]
        for k, row in enumerate(data):
            rec.write_row(0.01 * k, row)
        grown = tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()
    rec.close()
    kept = sum(1 for c in keep if c in ("time", *cols))
    assert grown < kept * 8 * 5_000 * 1.15 + 64 * 1024, grown    # was ~24 MB (rows as lists)
    assert rec.n_rows == 5_000 and rec.last_time == 0.01 * 4_999
    np.testing.assert_array_equal(rec.column("c2"), data[:, 3])    # NaN included
    np.testing.assert_array_equal(rec.column("y"), data[:, 0])
    np.testing.assert_array_equal(rec.column("time"), 0.01 * np.arange(5_000))
    assert rec.column("nope") is None
    np.testing.assert_array_equal(read_result(tmp_path)["c28"], data[:, 29])
