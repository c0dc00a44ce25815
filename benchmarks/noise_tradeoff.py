"""The noise trade-off: tracking error against smoothness of u for the parameter du_noise.

In process (cosim.simulate), scenario (a) (payload 1 -> 4 -> 1 kg) on the Table 1 arm, for each
value of ``du_noise`` (the RMS change of u per sample that measurement noise may cause; the
controller picks its smoothing level from the noise it measured while commissioning,
fmu_src/core/noise.py) and each sensor: white noise of 1e-4, 3e-4, 1e-3 rad, a 4096-count
encoder, and none. Prints RMS e (0-40 s), RMS du and the level taken.

    .venv/bin/python benchmarks/noise_tradeoff.py [--jobs 2]
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

SENSORS = {"none": (0.0, 0), "1e-4": (1e-4, 0), "3e-4": (3e-4, 0), "1e-3": (1e-3, 0),
           "enc4096": (0.0, 4096)}
DU_NOISE = (math.inf, 2.0, 1.0, 0.7, 0.4, 0.2)


def one(args):
    du_noise, sensor = args
    from cosim.simulate import SCENARIOS, Scenario, simulate
    from fmu_src.core import stack
    from fmu_src.core.config_file import default_config

    levels = []
    orig = stack.Controller._smoothing_level

    def spy(self, s):
        j = orig(self, s)
        levels.append(j)
        return j
    stack.Controller._smoothing_level = spy
    noise, q = SENSORS[sensor]
    sc = Scenario(f"a-{sensor}", 40.0, events=SCENARIOS["a"].events, noise_std=noise,
                  quantization=q, seed=1)
    r = simulate(sc, default_config().with_parameters({"du_noise": du_noise}))
    t = r["t"]
    w = t >= 0
    e, u = (r["y"] - r["y_d"])[w], r["u"][w]
    return (du_noise, sensor, r["status"], float(np.sqrt(np.mean(e ** 2))),
            float(np.sqrt(np.mean(np.diff(u) ** 2))), levels[0] if levels else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=1)
    args = ap.parse_args(argv)
    tasks = [(d, s) for d in DU_NOISE for s in SENSORS]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            res = list(ex.map(one, tasks))
    else:
        res = [one(t) for t in tasks]
    print("| du_noise [N.m] | " + " | ".join(f"{s}: RMS e / RMS du (level)" for s in SENSORS)
          + " |")
    print("|---" * (len(SENSORS) + 1) + "|")
    for d in DU_NOISE:
        cells = []
        for s in SENSORS:
            _, _, st, e, du, lv = next(x for x in res if x[0] == d and x[1] == s)
            cells.append(f"{e:.4f} / {du:.2f} ({lv})" if st == "ok" else st)
        print(f"| {d:g} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
