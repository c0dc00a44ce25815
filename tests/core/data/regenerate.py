"""Rewrite reference_trajectories.npz from the numpy path (the reference implementation).

Run deliberately, when the default configuration's behaviour changes on purpose (say why in the
commit and in docs/design.md): ``.venv/bin/python tests/core/data/regenerate.py``. The tests then
hold the compiled kernel, the plant's compiled step and every later optimisation to these
trajectories (1e-12 rad).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[2]))

import numpy as np  # noqa: E402

from cosim.simulate import simulate  # noqa: E402


def main() -> None:
    out = {}
    for name in ("a", "b"):
        r = simulate(name, use_kernel=False)
        assert r["status"] == "ok", r["message"]
        out.update({f"{name}_t": r["t"], f"{name}_y": r["y"], f"{name}_u": r["u"]})
    np.savez(HERE / "reference_trajectories.npz", **out)
    print("wrote", HERE / "reference_trajectories.npz")


if __name__ == "__main__":
    main()
