"""The figures of a run (cosim.engine.figures): decimated lines draw what the full lines draw, and
a run directory gets every figure its columns allow, without pyplot."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.engine.figures import envelope
from cosim.engine.recorder import CsvRecorder

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("n,columns", [(11_000, 792), (11_001, 792), (5_000, 7), (1_585, 792)])
def test_the_envelope_keeps_each_columns_minimum_and_maximum(n, columns):
    rng = np.random.default_rng(n)
    y = np.cumsum(rng.standard_normal(n)) + 5.0 * np.sin(np.arange(n) / 50.0)
    y[1000:1230] = np.nan                                  # a gap (t < 0 in the error plot)
    idx = envelope(y, columns)
    assert np.all(np.diff(idx) > 0) and idx[0] == 0 and idx[-1] == n - 1
    assert idx.size <= 2 * columns + 2 and idx.size < n
    width = -(-n // columns)
    for start in range(0, n, width):
        run = y[start:start + width]
        kept = y[idx[(idx >= start) & (idx < start + width)]]
        if np.isnan(run).all():
            assert kept.size >= 1 and np.isnan(kept).all()   # the gap stays a gap
        else:
            assert np.nanmin(kept) == np.nanmin(run) and np.nanmax(kept) == np.nanmax(run)


def test_the_envelope_of_a_short_line_is_the_line():
    np.testing.assert_array_equal(envelope(np.arange(10.0), 5), np.arange(10))
    with pytest.raises(ValueError, match="columns"):
        envelope(np.arange(10.0), 0)


def _write_run(directory: Path) -> None:
    t = np.arange(-200, 800) * 0.01
    yd = np.where(t > 0, np.sin(t), 0.0)
    y = yd + 0.01 * np.cos(7 * t)
    cols = {"y": y, "y_d": yd, "u": np.cos(t), "m_p": np.where(t < 3.0, 1.0, 4.0),
            "x_hat[1]": y, "y_i": y, "x_d[2]": np.cos(t), "x_d[3]": -np.sin(t),
            "x_d[4]": -np.cos(t)}
    with CsvRecorder(directory, list(cols)) as rec:
        for k in range(t.size):
            rec.write_row(t[k], [c[k] for c in cols.values()])
    (directory / "summary.json").write_text(json.dumps({"sample_offsets": {}}))


_DRAW = """
import sys
from cosim.engine.figures import make_figures
print(sorted(p.name for p in make_figures(sys.argv[1])))
print("matplotlib.pyplot" in sys.modules)
"""


def test_a_run_gets_the_figures_its_columns_allow_without_pyplot(tmp_path):
    _write_run(tmp_path)
    done = subprocess.run([sys.executable, "-c", _DRAW, str(tmp_path)], cwd=REPO,
                          capture_output=True, text=True, check=True)
    names, pyplot = done.stdout.strip().splitlines()
    assert names == str(["fig4_tracking_payload.png", "fig5_tracking.png", "fig6_membership.png",
                         "fig8_controls.png"])
    assert pyplot == "False"
    for name in eval(names):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (tmp_path / name).stat().st_size > 10_000
