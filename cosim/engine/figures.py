"""Figures of a run, drawn from its ``result.csv`` alone (the paper's Figs. 4-8).

``make_figures(run_dir)`` writes what the recorded columns allow:

- ``fig4_tracking_payload.png``  y and y_d with the payload (runs with payload events);
- ``fig5_tracking.png``          y, y_d, x_hat_1 and the identified system's output y_i; error below;
- ``fig6_membership.png``        the premise membership functions of the controller configuration;
- ``fig7_identified_functions.png`` identified against true functions along the trajectory, only
  for what output data can identify (normal form: alpha, beta and the prediction alpha + beta u of
  y''''; the true values follow from the recorded plant state and payload);
- ``fig8_controls.png``          virtual controls x_2d, x_3d, x_4d and u.

Times before 0 (commissioning) are shaded.

Speed (a first ``nfbc run`` draws these): matplotlib's object API on the Agg canvas (pyplot and its
backend machinery are never imported); every line of more samples than the axes have pixel columns
is drawn through :func:`envelope`, the samples of each column's minimum and maximum (the same
pixels: every column spans what the full line spans there); a step line through its change points;
fixed margins instead of ``bbox_inches="tight"`` (which draws every figure twice); titles placed
without measuring the tick labels; the plant's true functions evaluated on arrays, once per
payload value; only the drawn columns of ``result.csv`` parsed; PNGs at zlib level 1. A new
``nfbc run`` does not wait for matplotlib's import: :mod:`cosim.engine.figure_process` draws the
figures in a process started with the run (``make_figures`` hands the run directory to it), in
two processes once the run has ended (``processes=2``).

Each figure is written to a temporary file then renamed: an interrupted drawing leaves no
truncated PNG.
"""
from __future__ import annotations

import io
import json
import os
import sys
from pathlib import Path

import numpy as np

__all__ = ["make_figures", "prepare", "envelope"]

_DPI = 110
# zlib level of the PNGs: 1 instead of Pillow's 6 (the same pixels; fig7 of paper-100s: 107 kB
# instead of 93 kB, encoded in 24 ms instead of 40 ms)
_PNG_COMPRESSION = 1


def envelope(y: np.ndarray, columns: int) -> np.ndarray:
    """Indices of the samples of ``y`` that draw the same line at ``columns`` pixel columns.

    The samples are cut into ``columns`` runs of consecutive indices (each at most one column
    wide for samples evenly spaced in time); of each run the indices of its minimum and maximum
    are kept, with the first and last sample of ``y``. A run whose values are all NaN keeps its
    first index (the line's gap stays a gap). All indices when ``y`` has no more than
    ``2 * columns`` samples.

    Parameters
    ----------
    y : array, shape (n,)
    columns : int, >= 1

    Returns
    -------
    ndarray of int, increasing
    """
    y = np.asarray(y, dtype=float)
    n = y.size
    if columns < 1:
        raise ValueError(f"columns must be >= 1, got {columns!r}")
    if n <= 2 * columns:
        return np.arange(n)
    width = -(-n // columns)                         # samples per run (ceil)
    runs = -(-n // width)
    pad = runs * width - n
    lo = np.concatenate([y, np.full(pad, np.nan)]).reshape(runs, width)
    nan = np.isnan(lo)
    empty = nan.all(axis=1)
    start = np.arange(runs) * width
    i_min = start + np.argmin(np.where(nan, np.inf, lo), axis=1)
    i_max = start + np.argmax(np.where(nan, -np.inf, lo), axis=1)
    i_min[empty] = start[empty]
    i_max[empty] = start[empty]
    return np.unique(np.concatenate([[0, n - 1], i_min, i_max]))


def _columns(ax) -> int:
    """Pixel columns of ``ax``'s width at the figures' resolution."""
    fig = ax.figure
    return max(1, int(round(ax.get_position().width * fig.get_figwidth() * _DPI)))


def _step_idx(y: np.ndarray) -> np.ndarray:
    """Indices of a step line's change points (with its first and last sample)."""
    if y.size > 2:
        return np.unique(np.concatenate([[0, y.size - 1], np.flatnonzero(y[1:] != y[:-1]) + 1]))
    return np.arange(y.size)


class _Canvas:
    """Where the figures of one :func:`make_figures` call go, and how their lines are drawn.

    ``sink``: a directory (each figure written there through a temporary file, so that an
    interrupted write never leaves a truncated PNG) or a dict (``name -> PNG bytes``).
    ``decimate``: lines through :func:`envelope` (False: every sample, to compare the pixels).
    """

    def __init__(self, sink, decimate: bool = True):
        self.sink = sink
        self.decimate = decimate
        self.written: list[Path] = []

    def line(self, ax, t, y, *args, **kwargs):
        """``ax.plot(t, y, ...)``, through :func:`envelope` at the axes' pixel width."""
        y = np.asarray(y)
        if not self.decimate:
            return ax.plot(t, y, *args, **kwargs)
        idx = envelope(y, _columns(ax))
        return ax.plot(t[idx], y[idx], *args, **kwargs)

    def step_post(self, ax, t, y, *args, **kwargs):
        """``ax.step(t, y, where="post", ...)``, through the change points of ``y`` alone."""
        y = np.asarray(y)
        idx = _step_idx(y) if self.decimate else np.arange(y.size)
        return ax.step(t[idx], y[idx], *args, where="post", **kwargs)

    def save(self, fig, name: str, right: float = 0.25, hspace: float = 0.12) -> None:
        """Write ``fig`` as PNG with fixed margins [in] (a layout engine or
        ``bbox_inches="tight"`` would draw the figure twice: a third of the time of a figure)."""
        w, h = fig.get_figwidth(), fig.get_figheight()
        fig.subplots_adjust(left=1.05 / w, right=1.0 - right / w, bottom=0.5 / h,
                            top=1.0 - 0.35 / h, hspace=hspace)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=_DPI, pil_kwargs={"compress_level": _PNG_COMPRESSION})
        self.write(name, buf.getvalue())

    def write(self, name: str, png: bytes) -> None:
        """Store the PNG bytes of figure ``name``."""
        if isinstance(self.sink, dict):
            self.sink[name] = png
            return
        path = Path(self.sink) / name
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(png)
        os.replace(tmp, path)
        self.written.append(path)


def _figure(**kwargs):
    """A matplotlib Figure on the Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


# The columns the figures draw (the others of result.csv are not parsed).
_COLUMNS = ("time", "y", "y_d", "u", "m_p", "x[1]", "x[2]", "x[3]", "x[4]", "x_hat[1]", "y_i",
            "sigma_hat", "x_d[2]", "x_d[3]", "x_d[4]", "f_hat[4]", "g_hat[4]")


def _load(run_dir: Path) -> dict[str, np.ndarray]:
    """The drawn columns of ``result.csv``, paired by sample when ``summary.json`` gives the
    columns' offsets (a Jacobi run: the controller's columns one row late;
    cosim.engine.metrics.pair_samples)."""
    from cosim.engine.metrics import pair_samples
    from cosim.engine.recorder import read_result

    data = read_result(Path(run_dir) / "result.csv", columns=_COLUMNS)
    out = {name: np.atleast_1d(np.asarray(data[name])) for name in data.dtype.names}
    try:
        offsets = json.loads((Path(run_dir) / "summary.json").read_text())["sample_offsets"]
    except (OSError, ValueError, KeyError, TypeError):
        return out
    names = [n for n in out if n != "time"]
    t, cols = pair_samples(out["time"], [out[n] for n in names],
                           [int(offsets.get(n, 0)) for n in names])
    return {"time": t, **dict(zip(names, cols))}


def _shade(ax, t):
    if t.size and t[0] < 0:
        ax.axvspan(t[0], 0.0, color="0.92", zorder=0, lw=0)


# Membership figures drawn by prepare(): (configuration, PNG bytes). make_figures writes these
# bytes for a run whose configuration equals one of them instead of drawing the figure again.
_PREPARED: list[tuple[object, bytes]] = []
_MEMBERSHIP = "fig6_membership.png"


def make_figures(run_dir, config=None, *, decimate: bool = True, processes: int = 1) -> list[Path]:
    """Write every figure the recorded columns allow into ``run_dir``; returns their paths.

    Parameters
    ----------
    run_dir : path
        A run directory holding ``result.csv``.
    config : ControllerConfig, optional
        For the membership functions (default: the run's configuration, named in its
        ``summary.json``, else the shipped default configuration).
    decimate : bool
        Lines of more samples than their axes have pixel columns drawn through :func:`envelope`
        (the same pixels but for anti-aliasing); False draws every sample.
    processes : int
        2: the figures shared between this process and one forked from it once the data are
        read (where ``os.fork`` exists: the figures are independent, and drawing them is
        CPU-bound Python that holds the GIL); 1: all drawn here.

    Within the ``with`` block of a :class:`cosim.engine.figure_process.FigureProcess` (``nfbc
    run`` starts one with the run), a call with the default arguments hands ``run_dir`` to that
    process, prepared while the run stepped, and returns what it drew (drawing them here, with
    a line on stderr, if that process has ended before).
    """
    from cosim.engine.figure_process import ProcessLost, active

    process = active() if config is None and decimate and processes == 1 else None
    if process is not None:
        try:
            return process.draw(run_dir)
        except ProcessLost as exc:              # drawn here instead
            print(f"nfbc: {exc}; drawing the figures in this process", file=sys.stderr)
    run_dir = Path(run_dir)
    d = _load(run_dir)
    jobs = [job for job in _jobs(_config(run_dir, config)) if job[2](None, d)]
    names = [name for name, _, _ in jobs]
    with _style():
        if processes > 1 and hasattr(os, "fork") and len(jobs) > 1:
            written = _forked(jobs, d, run_dir, decimate)
        else:
            canvas = _Canvas(run_dir, decimate)
            for _, _, draw in jobs:
                draw(canvas, d)
            written = canvas.written
    return sorted(written, key=lambda p: names.index(p.name))


def _style():
    """The settings the figures are drawn with: titles at the top of their axes, where
    matplotlib's default (``axes.titley`` None) would put them too, as no axes has tick labels
    on top, after measuring every axes' tick labels at each drawing (5-7 % of a figure's time)."""
    from matplotlib import rc_context

    return rc_context({"axes.titley": 1.0})


def _config(run_dir: Path, config):
    from fmu_src.core.config_file import default_config

    return config or _run_config(run_dir) or default_config()


def _jobs(cfg) -> list:
    """The figures in the order they are written: ``(file name, cost, draw)``.

    ``draw(canvas, d)`` draws the figure from the columns ``d``; ``draw(None, d)`` tells whether
    ``d`` has its columns. ``cost``: the CPU time of a warm draw of paper-100s [0.1 s], to share
    the figures between processes.
    """
    prepared = next((png for c, png in _PREPARED if c == cfg), None)

    def membership(canvas, d):
        if canvas is not None:
            if prepared is not None:
                canvas.write(_MEMBERSHIP, prepared)
            else:
                _membership(canvas, cfg)
        return True

    return [("fig4_tracking_payload.png", 1.5, _tracking_payload),
            ("fig5_tracking.png", 1.4, _tracking),
            (_MEMBERSHIP, 1.0 if prepared is None else 0.0, membership),
            ("fig7_identified_functions.png", 2.4, _identified),
            ("fig8_controls.png", 2.0, _controls)]


def _forked(jobs, d: dict, run_dir: Path, decimate: bool) -> list[Path]:
    """Draw ``jobs`` here and in one child forked from this process, shared by cost (longest
    first, each to the less loaded process); the child reports what it wrote through a pipe."""
    loads, shares = [0.0, 0.0], ([], [])
    for job in sorted(jobs, key=lambda j: -j[1]):
        k = 0 if loads[0] <= loads[1] else 1
        loads[k] += job[1]
        shares[k].append(job)
    r, w = os.pipe()
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:                                   # the child: its share, then _exit
        status = 1
        try:
            os.close(r)
            canvas = _Canvas(run_dir, decimate)
            for _, _, draw in shares[1]:
                draw(canvas, d)
            os.write(w, json.dumps([str(p) for p in canvas.written]).encode())
            status = 0
        except BaseException:
            import traceback

            traceback.print_exc()
            sys.stderr.flush()
        finally:
            os._exit(status)
    os.close(w)
    try:
        canvas = _Canvas(run_dir, decimate)
        for _, _, draw in shares[0]:
            draw(canvas, d)
    finally:
        with os.fdopen(r, "rb") as f:
            report = f.read()
        _, status = os.waitpid(pid, 0)
    if status != 0:
        raise RuntimeError(f"figures: the forked drawing process failed (wait status {status}; "
                           "its traceback is on stderr)")
    return canvas.written + [Path(p) for p in json.loads(report)]


def prepare(config=None):
    """Make the next :func:`make_figures` in this process faster: a generator of short steps.

    For a process started beside a co-simulation (:mod:`cosim.engine.figure_process`): each
    ``next()`` does one step, and the caller may stop between two. The steps: import matplotlib;
    import the other modules the figures use and draw the membership figure of ``config``
    (default: the shipped default configuration), which needs no run data (a run with this
    configuration gets these very bytes) and loads the fonts and the PNG encoder. (Drawing the
    other figures once on synthetic data as well was measured to make their real drawing no
    faster: 0.67 s of CPU either way on paper-100s.)
    """
    _figure()
    yield "matplotlib"
    import cosim.engine.metrics  # noqa: F401  (what make_figures imports: read the data, fig7)
    import cosim.engine.recorder  # noqa: F401
    import plant_model.flexible_joint  # noqa: F401
    from fmu_src.core.config_file import default_config

    cfg = config or default_config()
    if not any(c == cfg for c, _ in _PREPARED):
        sink: dict[str, bytes] = {}
        with _style():
            _membership(_Canvas(sink), cfg)
        _PREPARED.append((cfg, sink[_MEMBERSHIP]))
    yield "membership"


def _error(d: dict):
    """Tracking error ``y - y_d`` from t = 0 (NaN before: tracking starts at t = 0), or None."""
    if not {"y", "y_d"} <= set(d):
        return None
    return np.where(d["time"] >= 0, d["y"] - d["y_d"], np.nan)


def _tracking_frame(canvas, t, d: dict, y_label: str):
    """The frame of Figs. 4 and 5: a tracking panel above an error panel, y_d and y drawn."""
    fig = _figure(figsize=(9, 5.5))
    ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
    canvas.line(ax1, t, d["y_d"], "k--", lw=1.2, label="$y_d$")
    canvas.line(ax1, t, d["y"], "C0", lw=1.0, label=y_label)
    return fig, ax1, ax2


def _error_panel(canvas, ax1, ax2, t, e) -> None:
    """The error panel of Figs. 4 and 5, and the commissioning shading of both panels."""
    canvas.line(ax2, t, e, "C0", lw=0.8)
    ax2.set_ylabel("$y - y_d$ [rad]")
    ax2.set_xlabel("time [s]")
    for ax in (ax1, ax2):
        _shade(ax, t)


def _tracking_payload(canvas, d: dict) -> bool | None:
    """Paper Fig. 4: y and y_d with the payload (runs whose payload changes)."""
    t, e, mp = d["time"], _error(d), d.get("m_p")
    if e is None or mp is None or not np.ptp(mp) > 0 or canvas is None:
        return e is not None and mp is not None and np.ptp(mp) > 0
    fig, ax1, ax2 = _tracking_frame(canvas, t, d, "$y = x_1$")
    ax1.set_ylabel("link angle [rad]")
    axp = ax1.twinx()
    canvas.step_post(axp, t, mp, "C3", lw=0.8, alpha=0.7)
    axp.set_ylabel("payload $m_p$ [kg]", color="C3")
    ax1.legend(loc="upper right")
    ax1.set_title("Tracking under payload change (paper Fig. 4)")
    _error_panel(canvas, ax1, ax2, t, e)
    ax2.set_xlim(ax1.get_xlim())
    canvas.save(fig, "fig4_tracking_payload.png", right=0.75)


def _tracking(canvas, d: dict) -> bool | None:
    """Paper Fig. 5: y, y_d, x_hat_1 and the identified system's output y_i; error below."""
    t, e, have = d["time"], _error(d), set(d)
    if e is None or canvas is None:
        return e is not None
    fig, ax1, ax2 = _tracking_frame(canvas, t, d, "$y$")
    if "x_hat[1]" in have:
        canvas.line(ax1, t, d["x_hat[1]"], "C1:", lw=1.2, label=r"$\hat y = \hat x_1$")
    if "y_i" in have:
        canvas.line(ax1, t, d["y_i"], "C2-.", lw=1.0, label=r"identified system $y_i = \xi_1$")
    ax1.set_ylabel("[rad]")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.set_title("Tracking (paper Fig. 5)")
    _error_panel(canvas, ax1, ax2, t, e)
    canvas.save(fig, "fig5_tracking.png")


def _controls(canvas, d: dict) -> bool | None:
    """Paper Fig. 8: virtual controls x_2d, x_3d, x_4d and u."""
    t, have = d["time"], set(d)
    xd = [f"x_d[{i}]" for i in range(2, 5) if f"x_d[{i}]" in have]
    if not xd or "u" not in have or canvas is None:
        return bool(xd) and "u" in have
    fig = _figure(figsize=(9, 1.8 * (len(xd) + 1)))
    axes = fig.subplots(len(xd) + 1, 1, sharex=True)
    for ax, name in zip(axes, xd):
        canvas.line(ax, t, d[name], lw=0.8)
        ax.set_ylabel(f"${name[0]}_{{{name[4]}d}}$")
        _shade(ax, t)
    canvas.line(axes[-1], t, d["u"], "C3", lw=0.8)
    axes[-1].set_ylabel("u [N.m]")
    axes[-1].set_xlabel("time [s]")
    _shade(axes[-1], t)
    axes[0].set_title("Virtual controls and control (paper Fig. 8)")
    canvas.save(fig, "fig8_controls.png")


def _membership(canvas: _Canvas, cfg) -> None:
    """Paper Fig. 6: the premise membership functions of the controller configuration."""
    from fmu_src.core.anfis import bell

    funcs = [(f"{kind}{i}", getattr(cfg.structure, kind)[i - 1])
             for kind, i in cfg.structure.identified()]
    sets = [(name, m) for name, fn in funcs for m in fn.anfis.premises]
    seen, uniq = set(), []
    for name, m in sets:
        key = (m.signal, m.centers, m.widths, m.exponents)
        if key not in seen:
            seen.add(key)
            uniq.append((name, m))
    fig = _figure(figsize=(8, 2.4 * max(1, len(uniq))))
    axes = fig.subplots(max(1, len(uniq)), 1, squeeze=False)
    names = cfg.structure.names or tuple(f"x{i}" for i in range(1, cfg.structure.m + 1))
    for ax, (name, m) in zip(axes[:, 0], uniq):
        lo = min(c - 3 * a for c, a in zip(m.centers, m.widths))
        hi = max(c + 3 * a for c, a in zip(m.centers, m.widths))
        x = np.linspace(lo, hi, 400)
        for j, (c, a, b) in enumerate(zip(m.centers, m.widths, m.exponents), 1):
            ax.plot(x, [bell(v, c, a, b)[0] for v in x], label=f"$\\mu_{{{m.signal},{j}}}$")
        ax.set_xlabel(f"input {names[m.signal - 1]} (premise of {name})")
        ax.set_ylabel("membership")
        ax.legend(fontsize=7, ncol=min(5, m.size))
    axes[0, 0].set_title(f"Membership functions, configuration '{cfg.name}' (paper Fig. 6)")
    canvas.save(fig, _MEMBERSHIP, hspace=0.55)


def _run_config(run_dir: Path):
    """The controller configuration a co-simulation run used (its ``controller.config`` start
    value: a shipped name or TOML file), or None."""
    try:
        summary = json.loads((Path(run_dir) / "summary.json").read_text())
        name = summary.get("start_values", {}).get("controller.config")
    except (OSError, ValueError, AttributeError):
        return None
    if not isinstance(name, str) or name == "default":
        return None
    from fmu_src.core.config_file import load_config
    from fmu_src.core.configs import paper_config
    from fmu_src.core.config_file import DEFAULT_CONFIG_FILE
    if name == "paper":
        return paper_config()
    path = Path(name) if Path(name).is_absolute() else DEFAULT_CONFIG_FILE.parent / name
    try:
        return load_config(path)
    except ValueError:
        return None


def _identified(canvas, d: dict) -> bool | None:
    """Paper Fig. 7: alpha_hat, beta_hat and the predicted y'''' against the plant's true values
    (the true ones from the recorded plant state and payload)."""
    have = {"f_hat[4]", "g_hat[4]", "x[1]", "x[2]", "x[3]", "x[4]", "m_p", "u"} <= set(d)
    if not have or canvas is None:
        return have
    from plant_model.flexible_joint import FlexibleJointParams, normal_form_batch

    t = d["time"]
    base = FlexibleJointParams()
    x = np.vstack([d[f"x[{i}]"] for i in range(1, 5)])
    alpha, beta = np.empty(len(t)), np.empty(len(t))
    mp = d["m_p"]
    for value in np.unique(mp):       # one parameter set per payload value, all its rows at once
        rows = mp == value
        alpha[rows], beta[rows] = normal_form_batch(x[:, rows], base.with_(m_p=float(value)))
    u = d["u"]
    a_hat, b_hat = d["f_hat[4]"], d["g_hat[4]"]
    fig = _figure(figsize=(9, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    canvas.line(axes[0], t, alpha, "k", lw=1.0, label=r"true $\alpha$")
    canvas.line(axes[0], t, a_hat, "C1", lw=0.8, label=r"identified $\hat\alpha(\hat\zeta)$")
    axes[0].set_ylabel(r"$\alpha$ [rad/s$^4$]")
    canvas.line(axes[1], t, beta, "k", lw=1.0, label=r"true $\beta = g_2 g_4$")
    canvas.line(axes[1], t, b_hat, "C1", lw=0.8, label=r"identified $\hat\beta$")
    axes[1].set_ylabel(r"$\beta$ [rad/s$^4$/N.m]")
    canvas.line(axes[2], t, alpha + beta * u, "k", lw=1.0,
                label=r"true $y'''' = \alpha + \beta u$")
    canvas.line(axes[2], t, a_hat + b_hat * u, "C1", lw=0.8,
                label=r"identified $\hat\alpha + \hat\beta u$")
    if "sigma_hat" in d:
        canvas.line(axes[2], t, a_hat + b_hat * u + d["sigma_hat"], "C2", lw=0.6, alpha=0.8,
                    label=r"with observer's $\hat\sigma$")
    axes[2].set_ylabel(r"$y''''$")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper right")
        _shade(ax, t)
    axes[0].set_title("Identified vs true functions, normal form (paper Fig. 7); shaded: commissioning")
    canvas.save(fig, "fig7_identified_functions.png")
