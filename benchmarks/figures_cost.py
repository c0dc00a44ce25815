"""What the figures of ``nfbc run paper-100s`` cost, against another commit, and what they look like.

Prints, in one run on one machine (medians over ``--repeat`` runs, the cases interleaved so that
drift in the machine's load affects each alike; wall and CPU time, user + sys, of the process and
the processes it waited for):

1. new process: ``nfbc run paper-100s`` with and without figures, in this tree and in the tree
   of ``--base`` (a commit, extracted with ``git archive``; run with the same interpreter, the
   same FMUs, ``PYTHONPATH`` on that tree); the figures' share is (with - without), pairwise;
2. new process: ``make_figures`` alone on a finished run (``python -c``: matplotlib's import and
   the first drawing included), in both trees;
3. warm, in this process: ``make_figures`` on the run directory, this tree and the base tree's
   module; then this tree once prepared (what the figure process has done while the run
   stepped) with ``processes=2``, with the CPU time of each of the two processes;
4. pixels: this tree's figures against the base tree's (same run), and this tree's decimated
   figures against the same drawn from every sample (``decimate=False``): pixels changed, and
   line pixels (at least 64 levels from both backgrounds, white and the 0.92 shading, in some
   channel) of either farther than one pixel from the other's.

Not a test: figures depend on the machine and its load (the 1-min load average is printed).

    .venv/bin/python benchmarks/figures_cost.py [--base b8ede12] [--repeat 5]
"""
from __future__ import annotations

import argparse
import importlib.util
import io
import os
import resource
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from bench import _scenario_copy  # noqa: E402


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _cpu_all() -> float:
    a = resource.getrusage(resource.RUSAGE_SELF)
    return a.ru_utime + a.ru_stime + _cpu_children()


def _timed(cmd: list[str], cwd: Path, env: dict) -> tuple[float, float]:
    c0, t0 = _cpu_children(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, _cpu_children() - c0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()}")
    return wall, cpu


def _extract(rev: str, dest: Path) -> Path:
    """The tree of commit ``rev`` in ``dest`` (``git archive``; nothing of this tree touched)."""
    data = subprocess.run(["git", "archive", "--format=tar", rev], cwd=ROOT, check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def _median(xs: list[float]) -> str:
    return f"{statistics.median(xs):6.3f} ({min(xs):.2f}-{max(xs):.2f})"


def _load_module(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _pixels(path: Path):
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def compare_pixels(a_path: Path, b_path: Path) -> dict:
    """Pixels changed between two PNGs, line pixels of either beyond one pixel of the other's,
    and the largest channel change of the pixels farther than one pixel from any line pixel."""
    import numpy as np
    from scipy.ndimage import binary_dilation

    a, b = _pixels(a_path), _pixels(b_path)
    if a.shape != b.shape:
        return {"shape": [a.shape, b.shape]}

    def ink(x):
        return np.min([np.abs(x - level).max(axis=2) for level in (255, 235)], axis=0) >= 64

    near = np.ones((3, 3), bool)
    ia, ib = ink(a), ink(b)
    beyond = int(np.sum(ia & ~binary_dilation(ib, near)) + np.sum(ib & ~binary_dilation(ia, near)))
    changed = np.any(a != b, axis=2)
    along = binary_dilation(ia | ib, near)
    return {"pixels": int(changed.size), "changed": int(changed.sum()),
            "changed_pct": 100.0 * changed.mean(), "line_pixels": int(ia.sum()),
            "beyond_one_pixel": beyond,
            "max_change_off_lines": int(np.abs(a - b)[~along].max(initial=0))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="b8ede12", help="the commit to compare with")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    from cosim.build import build_fmus

    print(f"figures cost: python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average "
          f"(1 min) {os.getloadavg()[0]:.2f} at start; this tree vs {args.base}; median (min-max) "
          f"of {args.repeat}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        trees = {"this": ROOT, "base": _extract(args.base, tmp / "base")}
        root = tmp / "project"
        (root / "dist").mkdir(parents=True)
        build_fmus(root / "dist", ("plant", "controller"), package=False)
        scenario = _scenario_copy("paper-100s", root, tmp / "paper-100s.toml")
        envs = {k: {**os.environ, "PYTHONPATH": str(tree)} for k, tree in trees.items()}

        # 1. nfbc run, new processes
        runs = {(k, f): [] for k in trees for f in (True, False)}
        for i in range(args.repeat + 1):                 # the first round warms the file cache
            for k, tree in trees.items():
                for figures in (True, False):
                    out = tmp / f"run-{k}-{figures}-{i}"
                    cmd = [sys.executable, "-m", "cosim.cli", "run", str(scenario), "--out",
                           str(out), "--quiet"] + ([] if figures else ["--no-figures"])
                    result = _timed(cmd, tree, envs[k])
                    if i:
                        runs[(k, figures)].append(result)
        print("\n1. nfbc run paper-100s, new process            wall [s]              CPU [s]")
        for k in trees:
            w = [r[0] for r in runs[(k, True)]]
            wo = [r[0] for r in runs[(k, False)]]
            c = [r[1] for r in runs[(k, True)]]
            co = [r[1] for r in runs[(k, False)]]
            print(f"   {k:4s} with figures                          {_median(w)}   {_median(c)}")
            print(f"   {k:4s} --no-figures                          {_median(wo)}   {_median(co)}")
            print(f"   {k:4s} figures' share (with - without)       "
                  f"{_median([a - b for a, b in zip(w, wo)])}   "
                  f"{_median([a - b for a, b in zip(c, co)])}")

        # 2. make_figures alone in a new process
        run_dir = tmp / f"run-this-False-{args.repeat}"
        code = ("import sys; from cosim.engine.figures import make_figures; "
                "make_figures(sys.argv[1])")
        cold = {k: [] for k in trees}
        for i in range(args.repeat):
            for k, tree in trees.items():
                d = tmp / f"cold-{k}-{i}"
                d.mkdir()
                for name in ("result.csv", "summary.json"):
                    (d / name).write_bytes((run_dir / name).read_bytes())
                cold[k].append(_timed([sys.executable, "-c", code, str(d)], tree, envs[k]))
        prep = [_timed([sys.executable, "-c", "from cosim.engine import figures; "
                        "[*figures.prepare()]"], ROOT, envs["this"]) for _ in range(args.repeat)]
        print("\n2. make_figures alone, new process (imports included)")
        for k in trees:
            print(f"   {k:4s}                                        "
                  f"{_median([r[0] for r in cold[k]])}   {_median([r[1] for r in cold[k]])}")
        print(f"   this: what the figure process does during the run (start, imports,\n"
              f"         prepare)                               {_median([r[0] for r in prep])}"
              f"   {_median([r[1] for r in prep])}")

        # 3. warm, in this process: this tree and the base's module; then this tree once
        # prepared (the figure process's state: membership figure in memory) in two processes
        from cosim.engine import figures as this

        base = _load_module(trees["base"] / "cosim" / "engine" / "figures.py", "base_figures")

        def fresh(label: str) -> Path:
            d = tmp / f"warm-{label}"
            d.mkdir()
            for name in ("result.csv", "summary.json"):
                (d / name).write_bytes((run_dir / name).read_bytes())
            return d

        cases = {"this": lambda d: this.make_figures(d), "base": lambda d: base.make_figures(d)}
        warm = {k: [] for k in [*cases, "this, prepared, processes=2"]}
        for i in range(args.repeat + 1):
            for k, draw in cases.items():
                d = fresh(f"{i}-{k}")
                c0, t0 = _cpu_all(), time.perf_counter()
                draw(d)
                if i:
                    warm[k].append((time.perf_counter() - t0, _cpu_all() - c0))
        for _ in this.prepare():
            pass
        split = []                                       # CPU here, in the fork
        for i in range(args.repeat + 1):
            d = fresh(f"{i}-split")
            c0, t0, k0 = _cpu_all(), time.perf_counter(), _cpu_children()
            this.make_figures(d, processes=2)
            if i:
                wall, cpu, child = time.perf_counter() - t0, _cpu_all() - c0, _cpu_children() - k0
                warm["this, prepared, processes=2"].append((wall, cpu))
                split.append((cpu - child, child))
        print("\n3. make_figures warm, in process")
        for k, rows in warm.items():
            print(f"   {k:43s} {_median([r[0] for r in rows])}   {_median([r[1] for r in rows])}")
        print(f"   prepared, processes=2: CPU in this process (reading result.csv included) "
              f"{_median([r[0] for r in split])}, in the fork {_median([r[1] for r in split])}")

        # 4. pixels
        full = tmp / "full"
        full.mkdir()
        for name in ("result.csv", "summary.json"):
            (full / name).write_bytes((run_dir / name).read_bytes())
        this.make_figures(full, decimate=False)
        this_run = tmp / f"run-this-True-{args.repeat}"
        base_run = tmp / f"run-base-True-{args.repeat}"
        print("\n4. pixels (paper-100s)                  changed      line pixels beyond 1 px"
              "   max change off lines")
        for label, a_dir, b_dir in (("this vs base (nfbc run)", this_run, base_run),
                                    ("decimated vs every sample", this_run, full)):
            for png in sorted(a_dir.glob("*.png")):
                r = compare_pixels(png, b_dir / png.name)
                if "shape" in r:
                    print(f"   {label:26s} {png.name:30s} sizes differ: {r['shape']}")
                    continue
                print(f"   {label:26s} {png.name:30s} {r['changed']:6d} ({r['changed_pct']:.2f}%)"
                      f"  {r['beyond_one_pixel']:4d} of {r['line_pixels']:6d}"
                      f"  {r['max_change_off_lines']:4d}")
            names_a = sorted(p.name for p in a_dir.glob("*.png"))
            names_b = sorted(p.name for p in b_dir.glob("*.png"))
            if names_a != names_b:
                print(f"   {label}: figures differ: {names_a} vs {names_b}")
    print(f"\nload average (1 min) at end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
