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


# --- decimation, pixel by pixel -------------------------------------------------------------

def _ink(rgba: np.ndarray, threshold: int = 64) -> np.ndarray:
    """Pixels at least a quarter of the way from white to the line's black (its anti-aliased
    edge fainter than that is not counted as line)."""
    return (255 - rgba[..., :3].astype(int)).max(axis=2) >= threshold


def _beyond_one_pixel(a: np.ndarray, b: np.ndarray) -> int:
    """Ink pixels of either image farther than one pixel (3 x 3 neighbourhood) from the other's."""
    from scipy.ndimage import binary_dilation

    near = np.ones((3, 3), bool)
    return int(np.sum(a & ~binary_dilation(b, near)) + np.sum(b & ~binary_dilation(a, near)))


def _signals(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(42)
    k = np.arange(n)
    walk = np.cumsum(rng.standard_normal(n)) * 0.05 + np.sin(k / 300.0)
    chirp = np.sin(2 * np.pi * k * k / (8.0 * n))           # up to 1/4 cycle per sample
    spikes = np.zeros(n)
    spikes[rng.choice(n, 12, replace=False)] = rng.choice([-1.0, 1.0], 12)   # one sample each
    gap = np.sin(k / 500.0) + 0.1 * rng.standard_normal(n)
    gap[2000:2600] = np.nan
    return {"walk": walk, "chirp": chirp, "spikes": spikes, "gap": gap}


@pytest.mark.parametrize("name", ["walk", "chirp", "spikes", "gap"])
def test_a_decimated_line_draws_within_a_pixel_of_the_full_line(name):
    """11,000 samples on an axes about 700 pixels wide, drawn as the figures draw (Agg, their
    resolution) from every sample and through the envelope: each line's pixels lie within one
    pixel of the other's, from about 1,400 of the 11,000 points."""
    from cosim.engine.figures import _Canvas, _columns, _figure

    n = 11_000
    t = np.linspace(-10.0, 100.0, n)
    y = _signals(n)[name]
    images, points = [], []
    for decimate in (False, True):
        fig = _figure(figsize=(8, 3))
        ax = fig.add_axes((0.1, 0.1, 0.8, 0.8))
        ax.set_axis_off()
        (line,) = _Canvas({}, decimate).line(ax, t, y, "k", lw=0.8)
        ax.set_xlim(t[0], t[-1])
        ax.set_ylim(np.nanmin(y) - 0.1, np.nanmax(y) + 0.1)
        fig.canvas.draw()
        images.append(_ink(np.asarray(fig.canvas.buffer_rgba())))
        points.append(line.get_xdata().size)
    full, decimated = images
    assert points[0] == n and points[1] <= 2 * _columns(ax) + 2
    assert full.sum() > 1000                                # the line is there, in both
    assert _beyond_one_pixel(full, decimated) == 0


def _write_long_run(directory: Path, n: int = 11_000) -> None:
    """A run of paper-100s's length and columns (Figs. 5-8), its lines busy at pixel scale."""
    rng = np.random.default_rng(3)
    t = np.round(np.arange(n) * 0.01 - 10.0, 10)
    yd = np.where(t > 0, np.sin(t) * np.sign(np.sin(t / 10.0)), 0.0)
    y = yd + 0.01 * np.cos(7 * t) + 0.002 * rng.standard_normal(n)
    u = np.cos(t) + 0.3 * rng.standard_normal(n) * (t < 0)
    cols = {"y": y, "y_d": yd, "u": u, "m_p": np.ones(n), "x[1]": y, "x[2]": np.cos(t),
            "x[3]": 5 * y, "x[4]": 5 * np.cos(t), "x_hat[1]": y + 1e-3, "y_i": y - 1e-3,
            "sigma_hat": 50 * rng.standard_normal(n), "x_d[2]": np.cos(t),
            "x_d[3]": -np.sin(t) + 0.2 * rng.standard_normal(n), "x_d[4]": -np.cos(t),
            "f_hat[4]": 100 * np.sin(3 * t), "g_hat[4]": 1e4 + 100 * np.cos(t)}
    with CsvRecorder(directory, list(cols)) as rec:
        for k in range(n):
            rec.write_row(t[k], [c[k] for c in cols.values()])
    (directory / "summary.json").write_text(json.dumps({"sample_offsets": {}}))


def _pixels(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def _figure_ink(rgb: np.ndarray) -> np.ndarray:
    """Pixels at least 64 levels from both backgrounds of the figures (white, the shading's
    0.92 grey) in some channel."""
    return np.min([np.abs(rgb - level).max(axis=2) for level in (255, 235)], axis=0) >= 64


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    """The figures of a long run, drawn decimated (in two processes) and from every sample."""
    from cosim.engine.figures import make_figures

    base = tmp_path_factory.mktemp("long_run")
    dirs = {k: base / k for k in ("one", "two", "full")}
    for d in dirs.values():
        d.mkdir()
        _write_long_run(d) if d.name == "one" else None
    for k in ("two", "full"):
        for name in ("result.csv", "summary.json"):
            (dirs[k] / name).write_bytes((dirs["one"] / name).read_bytes())
    drawn = {"one": make_figures(dirs["one"]), "two": make_figures(dirs["two"], processes=2),
             "full": make_figures(dirs["full"], decimate=False)}
    return dirs, drawn


def test_figures_drawn_in_two_processes_are_those_drawn_in_one(long_run):
    dirs, drawn = long_run
    names = ["fig5_tracking.png", "fig6_membership.png", "fig7_identified_functions.png",
             "fig8_controls.png"]
    assert [p.name for p in drawn["one"]] == names and [p.name for p in drawn["two"]] == names
    assert [p.parent for p in drawn["two"]] == [dirs["two"]] * 4
    for name in names:
        np.testing.assert_array_equal(_pixels(dirs["one"] / name), _pixels(dirs["two"] / name))
    assert not list(dirs["two"].glob("*.tmp"))


def test_decimated_figures_stay_within_a_pixel_of_the_full_ones(long_run):
    """Every figure of 11,000 samples drawn from every sample and through the envelope: the same
    size; every line pixel of either within one pixel of the other's; and the pixels changed
    farther than one pixel from a line pixel changed by less than a line pixel differs from the
    background (anti-aliasing changes the shade of pixels along the lines, where fewer segments
    overlap, and of the lines seen faintly through a legend's translucent frame)."""
    from scipy.ndimage import binary_dilation

    dirs, _ = long_run
    for path in sorted(dirs["full"].glob("*.png")):
        full, decimated = _pixels(path), _pixels(dirs["one"] / path.name)
        assert full.shape == decimated.shape, path.name
        ink_full, ink_decimated = _figure_ink(full), _figure_ink(decimated)
        assert _beyond_one_pixel(ink_full, ink_decimated) == 0, path.name
        along = binary_dilation(ink_full | ink_decimated, np.ones((3, 3), bool))
        assert np.abs(full - decimated)[~along].max(initial=0) < 64, path.name


def test_reading_some_columns_gives_their_values_of_a_full_read(tmp_path):
    from cosim.engine.recorder import read_result

    _write_run(tmp_path)
    full = read_result(tmp_path)
    some = read_result(tmp_path, columns=["u", "time", "x_d[3]", "absent"])
    assert some.dtype.names == ("time", "u", "x_d[3]")          # the file's order
    for name in some.dtype.names:
        np.testing.assert_array_equal(some[name], full[name])
    with pytest.raises(ValueError, match="none of the columns"):
        read_result(tmp_path, columns=["absent"])
