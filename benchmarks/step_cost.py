"""Where a co-simulation step of paper-100s goes: the FMPy master's calls, one at a time.

Loads the two FMUs of paper-100s (``ROOT/dist``) as the FMPy engine does, steps past the
controller's commissioning, then prints, in CPU time (``time.thread_time``: less sensitive than
wall time to a shared machine's load; medians of blocks):

1. the whole step, and each of the master's prepared calls inside the stepping loop (as they run
   there: after the other FMUs' work, caches as the loop leaves them): the plant's recorded values
   read, ``y`` set into the controller, the controller's ``fmi2DoStep``, its recorded values read,
   ``u`` set into the plant, the row written, the plant's ``fmi2DoStep``;
2. each FMI entry alone, repeated at one state, through each layer: the master's prepared call;
   FMPy's public ``FMU2Slave.fmi2GetReal`` ... (the arrays made once); the FMU's C function
   called through ctypes without any Python layer; the slave's Python method alone (no FMI
   binary): the differences are each layer's cost;
3. ``fmi2DoStep`` of each FMU through each layer, inside the loop (whole step with that call
   replaced), and its Python ``advance`` alone.

    .venv/bin/python benchmarks/step_cost.py [ROOT]

Not a test: figures depend on the machine and its load. The Python slaves are found among the
process's objects (``gc``), as only a benchmark would.
"""
from __future__ import annotations

import ctypes
import gc
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = Path(sys.argv[1]).resolve() if len(sys.argv) > 1 else HERE.parent
sys.path.insert(0, str(ROOT))

clock = time.thread_time


def main() -> int:
    from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference

    from cosim.engine.algorithms import (early_readers, gauss_seidel_step, post_step_readers,
                                         transfer_into, wiring)
    from cosim.engine.instance import Batch, FmuInstance, LogRouter
    from cosim.engine.recorder import CsvRecorder
    from cosim.scenarios.binding import bind
    from cosim.scenarios.schema import load_scenario

    sc = load_scenario("paper-100s", root=ROOT)
    plan = bind(sc)
    h, t0 = sc.step, sc.start_time
    w = wiring(plan)
    fmus = {f.name: FmuInstance(f.name, plan.models[f.name], LogRouter([])) for f in sc.fmus}
    order = list(plan.order)
    for name in order:
        fmus[name].instantiate()
        fmus[name].slave.setupExperiment(None, t0, sc.stop_time)
    for r, v in plan.start:
        fmus[r.instance].set(Batch([r]), [v], t0)
    for name in order:
        fmus[name].slave.enterInitializationMode()
    for _ in order:
        for name in order:
            transfer_into(fmus, w, name, t0)
    for name in order:
        fmus[name].slave.exitInitializationMode()
        fmus[name].initialized = True
    rec = CsvRecorder(Path(tempfile.mkdtemp()), plan.columns, keep=("time",))
    post = post_step_readers(plan)
    step = gauss_seidel_step(fmus, w, order, post, h, rec, early_readers(plan, w, post))
    ops = step.__closure__[0].cell_contents
    labels = ["plant: read its 6 recorded values", "controller: set y (from that read)",
              "controller: fmi2DoStep", "controller: read its 21 recorded values",
              "plant: set u (from that read)", "row written (recorder, flushed every 100 rows)",
              "plant: fmi2DoStep"]
    if len(ops) != len(labels):
        raise SystemExit(f"unexpected step plan: {len(ops)} calls")
    k = [0]

    def advance(n, calls=None):
        calls = calls or ops
        for _ in range(n):
            t = t0 + k[0] * h
            for op in calls:
                op(t)
            k[0] += 1
    advance(1200)                                   # past commissioning (1000 samples)

    print(f"paper-100s step, CPU time (thread_time), load average {os.getloadavg()[0]:.2f}")
    # 1. inside the loop
    empty = []
    for _ in range(5):
        a = clock()
        for _ in range(20000):
            clock()
        empty.append((clock() - a) / 20000)
    tick = statistics.median(empty)
    per = [[] for _ in ops]
    whole = []
    for _ in range(5):
        a = clock()
        advance(300)
        whole.append((clock() - a) / 300)
        tot = [0.0] * len(ops)
        for _ in range(300):
            t = t0 + k[0] * h
            for i, op in enumerate(ops):
                a = clock()
                op(t)
                tot[i] += clock() - a - tick
            k[0] += 1
        for i in range(len(ops)):
            per[i].append(tot[i] / 300)
    print(f"1. whole step {statistics.median(whole) * 1e6:7.1f} us; its calls:")
    for label, xs in zip(labels, per):
        print(f"   {label:52s} {statistics.median(xs) * 1e6:7.1f} us")

    # 2. one FMI entry at a time, layer by layer
    slaves = {type(o).__name__: o for o in gc.get_objects()
              if type(o).__name__ in ("NeuroFuzzyController", "FlexibleJointPlant")
              and hasattr(o, "vars")}
    slave_of = {"controller": slaves["NeuroFuzzyController"], "plant": slaves["FlexibleJointPlant"]}

    def bench(fn, n=3000, rep=5):
        out = []
        for _ in range(rep):
            a = clock()
            for _ in range(n):
                fn()
            out.append((clock() - a) / n)
        return statistics.median(out) * 1e6

    def c_function(inst, name):
        fn = inst.slave.dll[name]
        fn.restype = ctypes.c_int
        return fn

    print("2. one FMI entry, repeated at one state [us]: master | FMPy public | C via ctypes | "
          "Python slave method")
    for inst_name, kind in (("plant", "Real"), ("controller", "Real"), ("controller", "Integer")):
        inst, py_slave = fmus[inst_name], slave_of[inst_name]
        refs = [r for r in w.rec[inst_name].refs if r.type == kind]
        vrs = [r.vr for r in refs]
        n = len(vrs)
        ct = fmi2Real if kind == "Real" else fmi2Integer
        vr, buf, size = (fmi2ValueReference * n)(*vrs), (ct * n)(), ctypes.c_size_t(n)
        comp = ctypes.c_void_p(inst.slave.component)
        read = inst.reader(Batch(refs))
        public = getattr(inst.slave, f"fmi2Get{kind}")
        raw = c_function(inst, f"fmi2Get{kind}")
        method = getattr(py_slave, "get_real" if kind == "Real" else "get_integer")
        figures = (bench(lambda: read(0.0)), bench(lambda: public(comp, vr, size, buf)),
                   bench(lambda: raw(comp, vr, size, buf)), bench(lambda: method(vrs)))
        print(f"   {inst_name}: fmi2Get{kind} of {n:2d}            "
              + " | ".join(f"{x:5.2f}" for x in figures))
    for inst_name, var in (("controller", "y"), ("plant", "u")):
        inst, py_slave = fmus[inst_name], slave_of[inst_name]
        (ref,) = [b for _a, b in plan.connections if b.instance == inst_name and b.name == var]
        value = float(py_slave.vars[ref.vr].getter())
        vr, buf = (fmi2ValueReference * 1)(ref.vr), (fmi2Real * 1)(value)
        comp, one = ctypes.c_void_p(inst.slave.component), ctypes.c_size_t(1)
        write = inst.writer(Batch([ref]))
        public, raw = inst.slave.fmi2SetReal, c_function(inst, "fmi2SetReal")
        figures = (bench(lambda: write([value], 0.0)), bench(lambda: public(comp, vr, one, buf)),
                   bench(lambda: raw(comp, vr, one, buf)),
                   bench(lambda: py_slave.set_real([ref.vr], [value])))
        print(f"   {inst_name}: fmi2SetReal of {var}             "
              + " | ".join(f"{x:5.2f}" for x in figures))

    # 3. fmi2DoStep: the whole step with one FMU's doStep called through another layer
    print("3. whole step [us] with one fmi2DoStep through: master | FMPy public | C via ctypes | "
          "Python do_step (no FMI binary)")
    for inst_name, at in (("controller", 2), ("plant", 6)):
        inst, py_slave = fmus[inst_name], slave_of[inst_name]
        comp = ctypes.c_void_p(inst.slave.component)
        public = inst.slave.fmi2DoStep
        raw = c_function(inst, "fmi2DoStep")
        raw.argtypes = (ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int)
        variants = [ops[at], lambda t: public(comp, t, h, 1), lambda t: raw(comp, t, h, 1),
                    lambda t: py_slave.do_step(t, h)]
        runs = [[] for _ in variants]
        for _ in range(4):
            for i, v in enumerate(variants):
                calls = list(ops)
                calls[at] = v
                a = clock()
                advance(100, calls)
                runs[i].append((clock() - a) / 100 * 1e6)
        print(f"   {inst_name:10s}                             "
              + " | ".join(f"{statistics.median(r):5.1f}" for r in runs))
    rec.close()
    for inst in fmus.values():
        inst.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
