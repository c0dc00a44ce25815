"""The figures of a study (matplotlib, from the run records): heat map or line over the grid,
histogram and empirical CDF of a Monte Carlo study."""
from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .expansion import RunSpec
from .records import finite
from .schema import Study

__all__ = ["make_figures"]


def _axis_label(study: Study, name: str) -> str:
    return f"{name} (x nominal)" if name in study.relative else name


def make_figures(study: Study, runs: Sequence[RunSpec], records: Mapping[str, Mapping],
                 out_dir: Path) -> list[Path]:
    """Heat map (2-D grid) or line (1-D grid) of the metric; histogram and CDF (Monte Carlo)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    out_dir = Path(out_dir)
    metric = study.metric
    paths = []
    anchor_runs = [r for r in runs if r.controller != "nfbc"]
    runs = [r for r in runs if r.controller == "nfbc"]

    def value(rec: Mapping | None) -> float:
        if rec is None or rec["status"] != "ok":
            return math.nan
        v = rec["metrics"].get(metric)
        return float(v) if finite(v) else math.nan

    if len(study.grid) in (1, 2):
        shape = tuple(len(a.values) for a in study.grid)
        cells: dict[tuple[int, ...], list[float]] = {}
        bad: dict[tuple[int, ...], Counter] = {}
        for r in runs:
            rec = records.get(r.run_id)
            cells.setdefault(r.grid_index, []).append(value(rec))
            if rec is not None and rec["status"] != "ok":
                bad.setdefault(r.grid_index, Counter())[rec["status"]] += 1
        grid = np.full(shape, math.nan)
        for gi, vs in cells.items():
            fin = [v for v in vs if math.isfinite(v)]
            if fin:
                grid[gi] = float(np.median(fin))
        agg = "median over samples of " if study.samples is not None else ""
        fig, ax = plt.subplots(figsize=(7.0, 5.0), constrained_layout=True)
        if len(study.grid) == 2:
            ax_x, ax_y = study.grid[1], study.grid[0]
            fin = grid[np.isfinite(grid)]
            norm = None
            if fin.size and fin.min() > 0 and fin.max() / fin.min() > 20:
                norm = LogNorm(vmin=fin.min(), vmax=fin.max())
            cmap = matplotlib.colormaps["viridis"].with_extremes(bad="0.8")
            im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap,
                           norm=norm)
            fig.colorbar(im, ax=ax, label=f"{agg}{metric}")
            ax.set_xticks(range(len(ax_x.values)), [f"{v:g}" for v in ax_x.values])
            ax.set_yticks(range(len(ax_y.values)), [f"{v:g}" for v in ax_y.values])
            ax.set_xlabel(_axis_label(study, ax_x.name))
            ax.set_ylabel(_axis_label(study, ax_y.name))
            for (i, j), v in np.ndenumerate(grid):
                txt = f"{v:.3g}" if math.isfinite(v) else ""
                if (i, j) in bad:
                    txt = (txt + "\n" if txt else "") + ", ".join(
                        f"{n} {s}" for s, n in sorted(bad[(i, j)].items()))
                if txt:
                    light = math.isfinite(v) and float(im.norm(v)) > 0.6
                    ax.text(j, i, txt, ha="center", va="center", fontsize=7,
                            color="k" if light or not math.isfinite(v) else "w")
            name = f"heatmap_{metric}.png"
        else:
            a = study.grid[0]
            xs = np.asarray([float(v) for v in a.values]) if all(
                finite(v) for v in a.values) else np.arange(len(a.values))
            ax.plot(xs, grid, "o-")
            for gi, c in bad.items():
                ax.annotate(", ".join(f"{n} {s}" for s, n in sorted(c.items())),
                            (xs[gi[0]], np.nanmax(grid) if np.isfinite(grid).any() else 0),
                            fontsize=7, rotation=90, ha="center", va="bottom")
            ax.set_xlabel(_axis_label(study, a.name))
            ax.set_ylabel(f"{agg}{metric}")
            ax.grid(True, alpha=0.3)
            name = f"line_{metric}.png"
        n_bad = sum(sum(c.values()) for c in bad.values())
        ax.set_title(f"{study.name}: {metric} ({n_bad} of {len(runs)} runs not ok)")
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        paths.append(out_dir / name)

    if study.samples is not None:
        vals = np.asarray([value(records.get(r.run_id)) for r in runs])
        fin = np.sort(vals[np.isfinite(vals)])
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10.0, 4.0), constrained_layout=True)
        if fin.size:
            logx = fin.min() > 0 and fin.max() / fin.min() > 20
            bins = (np.geomspace(fin.min(), fin.max(), 25) if logx
                    else min(25, max(5, fin.size // 3)))
            a1.hist(fin, bins=bins, color="C0", edgecolor="w")
            a2.step(fin, np.arange(1, fin.size + 1) / len(runs), where="post",
                    label="this controller" if anchor_runs else None)
            if anchor_runs:
                av = np.asarray([value(records.get(r.run_id)) for r in anchor_runs])
                af = np.sort(av[np.isfinite(av)])
                if af.size:
                    a2.step(af, np.arange(1, af.size + 1) / len(anchor_runs), where="post",
                            color="C3", ls="--", label=f"anchor: {study.anchor}")
                a2.legend(loc="lower right", fontsize=8)
            for p in (50, 95):
                q = float(np.percentile(fin, p))
                a2.axvline(q, color="0.5", ls=":", lw=1)
                a2.text(q, 0.02, f" p{p}", color="0.4", fontsize=8)
            if logx:
                a1.set_xscale("log")
                a2.set_xscale("log")
        n_done = sum(1 for r in runs if r.run_id in records)
        a1.set_xlabel(metric)
        a1.set_ylabel("runs")
        a2.set_xlabel(metric)
        a2.set_ylabel("fraction of all runs <= x")
        a2.set_ylim(0, 1)
        a2.grid(True, alpha=0.3)
        fig.suptitle(f"{study.name}: {fin.size} ok of {n_done} finished ({len(runs)} runs); "
                     "the CDF ends below 1 by the runs not ok")
        name = f"distribution_{metric}.png"
        fig.savefig(out_dir / name, dpi=120)
        plt.close(fig)
        paths.append(out_dir / name)
    return paths
