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
fixed margins instead of ``bbox_inches="tight"`` (which draws every figure twice); the plant's true
functions evaluated once per payload value's parameter set, not rebuilt per row.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["make_figures", "envelope"]

_DPI = 110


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


def _line(ax, t, y, *args, **kwargs):
    """``_line(ax, t, y, ...)`` through :func:`envelope` at the figure's pixel width."""
    fig = ax.figure
    columns = max(1, int(round(ax.get_position().width * fig.get_figwidth() * _DPI)))
    idx = envelope(y, columns)
    return ax.plot(t[idx], np.asarray(y)[idx], *args, **kwargs)


def _step_post(ax, t, y, *args, **kwargs):
    """``ax.step(t, y, where="post", ...)`` through the change points of ``y`` alone."""
    y = np.asarray(y)
    if y.size > 2:
        idx = np.unique(np.concatenate([[0, y.size - 1], np.flatnonzero(y[1:] != y[:-1]) + 1]))
    else:
        idx = np.arange(y.size)
    return ax.step(t[idx], y[idx], *args, where="post", **kwargs)


def _figure(**kwargs):
    """A matplotlib Figure on the Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path, right: float = 0.25, hspace: float = 0.12) -> Path:
    """Write ``fig`` as PNG with fixed margins [in] (a layout engine or ``bbox_inches="tight"``
    would draw the figure twice: a third of the time of a figure)."""
    w, h = fig.get_figwidth(), fig.get_figheight()
    fig.subplots_adjust(left=1.05 / w, right=1.0 - right / w, bottom=0.5 / h, top=1.0 - 0.35 / h,
                        hspace=hspace)
    fig.savefig(path, dpi=_DPI)
    return path


def _load(run_dir: Path) -> dict[str, np.ndarray]:
    """The columns of ``result.csv``, paired by sample when ``summary.json`` gives the columns'
    offsets (a Jacobi run: the controller's columns one row late; cosim.engine.metrics.pair_samples)."""
    from cosim.engine.metrics import pair_samples
    from cosim.engine.recorder import read_result

    data = read_result(Path(run_dir) / "result.csv")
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


def make_figures(run_dir, config=None) -> list[Path]:
    """Write every figure the recorded columns allow into ``run_dir``; returns their paths.

    Parameters
    ----------
    run_dir : path
        A run directory holding ``result.csv``.
    config : ControllerConfig, optional
        For the membership functions (default: the shipped default configuration).
    """
    run_dir = Path(run_dir)
    d = _load(run_dir)
    t = d["time"]
    out = []

    def save(fig, name, **kw):
        out.append(_save(fig, run_dir / name, **kw))

    have = set(d)
    e = d["y"] - d["y_d"] if {"y", "y_d"} <= have else None
    if e is not None:
        e = np.where(t >= 0, e, np.nan)          # tracking error: tracking starts at t = 0
    mp = d.get("m_p")
    if e is not None and mp is not None and np.ptp(mp) > 0:
        fig = _figure(figsize=(9, 5.5))
        ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
        _line(ax1, t, d["y_d"], "k--", lw=1.2, label="$y_d$")
        _line(ax1, t, d["y"], "C0", lw=1.0, label="$y = x_1$")
        ax1.set_ylabel("link angle [rad]")
        axp = ax1.twinx()
        _step_post(axp, t, mp, "C3", lw=0.8, alpha=0.7)
        axp.set_ylabel("payload $m_p$ [kg]", color="C3")
        ax1.legend(loc="upper right")
        ax1.set_title("Tracking under payload change (paper Fig. 4)")
        _line(ax2, t, e, "C0", lw=0.8)
        ax2.set_ylabel("$y - y_d$ [rad]")
        ax2.set_xlabel("time [s]")
        for ax in (ax1, ax2):
            _shade(ax, t)
        ax2.set_xlim(ax1.get_xlim())
        save(fig, "fig4_tracking_payload.png", right=0.75)

    if e is not None:
        fig = _figure(figsize=(9, 5.5))
        ax1, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.3]})
        _line(ax1, t, d["y_d"], "k--", lw=1.2, label="$y_d$")
        _line(ax1, t, d["y"], "C0", lw=1.0, label="$y$")
        if "x_hat[1]" in have:
            _line(ax1, t, d["x_hat[1]"], "C1:", lw=1.2, label=r"$\hat y = \hat x_1$")
        if "y_i" in have:
            _line(ax1, t, d["y_i"], "C2-.", lw=1.0, label=r"identified system $y_i = \xi_1$")
        ax1.set_ylabel("[rad]")
        ax1.legend(loc="upper right", fontsize=8)
        ax1.set_title("Tracking (paper Fig. 5)")
        _line(ax2, t, e, "C0", lw=0.8)
        ax2.set_ylabel("$y - y_d$ [rad]")
        ax2.set_xlabel("time [s]")
        for ax in (ax1, ax2):
            _shade(ax, t)
        save(fig, "fig5_tracking.png")

    out.append(_membership(run_dir, config))

    if {"f_hat[4]", "g_hat[4]", "x[1]", "m_p"} <= have:
        out.append(_identified(run_dir, d))

    xd = [f"x_d[{i}]" for i in range(2, 5) if f"x_d[{i}]" in have]
    if xd and "u" in have:
        fig = _figure(figsize=(9, 1.8 * (len(xd) + 1)))
        axes = fig.subplots(len(xd) + 1, 1, sharex=True)
        for ax, name in zip(axes, xd):
            _line(ax, t, d[name], lw=0.8)
            ax.set_ylabel(f"${name[0]}_{{{name[4]}d}}$")
            _shade(ax, t)
        _line(axes[-1], t, d["u"], "C3", lw=0.8)
        axes[-1].set_ylabel("u [N.m]")
        axes[-1].set_xlabel("time [s]")
        _shade(axes[-1], t)
        axes[0].set_title("Virtual controls and control (paper Fig. 8)")
        save(fig, "fig8_controls.png")
    return [p for p in out if p is not None]


def _membership(run_dir: Path, config) -> Path:
    from fmu_src.core.anfis import bell
    from fmu_src.core.config_file import default_config

    cfg = config or _run_config(run_dir) or default_config()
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
    return _save(fig, run_dir / "fig6_membership.png", hspace=0.55)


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


def _identified(run_dir: Path, d: dict) -> Path:
    """alpha_hat, beta_hat and the predicted y'''' against the plant's true values."""
    from plant_model.flexible_joint import FlexibleJointParams, true_functions

    t = d["time"]
    base = FlexibleJointParams()
    x = np.column_stack([d[f"x[{i}]"] for i in range(1, 5)])
    alpha, beta = np.empty(len(t)), np.empty(len(t))
    cache = {}
    for k in range(len(t)):
        mp = float(d["m_p"][k])
        p = cache.get(mp)
        if p is None:                 # one parameter set per payload value, not per row
            p = cache[mp] = base.with_(m_p=mp)
        tf = true_functions(x[k], p)
        alpha[k], beta[k] = tf["alpha"], tf["beta"]
    u = d["u"]
    a_hat, b_hat = d["f_hat[4]"], d["g_hat[4]"]
    fig = _figure(figsize=(9, 7.5))
    axes = fig.subplots(3, 1, sharex=True)
    _line(axes[0], t, alpha, "k", lw=1.0, label=r"true $\alpha$")
    _line(axes[0], t, a_hat, "C1", lw=0.8, label=r"identified $\hat\alpha(\hat\zeta)$")
    axes[0].set_ylabel(r"$\alpha$ [rad/s$^4$]")
    _line(axes[1], t, beta, "k", lw=1.0, label=r"true $\beta = g_2 g_4$")
    _line(axes[1], t, b_hat, "C1", lw=0.8, label=r"identified $\hat\beta$")
    axes[1].set_ylabel(r"$\beta$ [rad/s$^4$/N.m]")
    _line(axes[2], t, alpha + beta * u, "k", lw=1.0, label=r"true $y'''' = \alpha + \beta u$")
    _line(axes[2], t, a_hat + b_hat * u, "C1", lw=0.8, label=r"identified $\hat\alpha + \hat\beta u$")
    if "sigma_hat" in d:
        _line(axes[2], t, a_hat + b_hat * u + d["sigma_hat"], "C2", lw=0.6, alpha=0.8,
                     label=r"with observer's $\hat\sigma$")
    axes[2].set_ylabel(r"$y''''$")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper right")
        _shade(ax, t)
    axes[0].set_title("Identified vs true functions, normal form (paper Fig. 7); shaded: commissioning")
    return _save(fig, run_dir / "fig7_identified_functions.png")
