"""``nfbc``: build the FMUs, list and run co-simulation scenarios and studies, compare controllers
on a scenario, validate FMUs, point built FMUs at another Python (``nfbc fmu-python``).

Exit status: 0 success; 1 the run failed (an FMU returned discard/error/fatal) or an FMU has
validation problems; 2 broken input (unknown scenario, malformed TOML, unknown variable, missing
or broken FMU file) with a one-line reason on stderr; 130 interrupted (SIGINT or SIGTERM). ``nfbc
sweep`` exits 0 once every run of the study has a record, whatever the runs' statuses (they are
its data). ``nfbc compare`` exits 1 if any controller's run failed.

Interrupting ``nfbc run`` (Ctrl-C, SIGTERM): the run stops between two communication steps, so
``result.csv`` keeps every finished step and ``summary.json`` says ``"interrupted"``; a second
signal stops at once (possibly inside an FMU call, which then fails).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130


class UsageError(Exception):
    """Broken input: reported as one line, exit status 2."""


def _err(msg: str) -> None:
    print(f"nfbc: error: {' '.join(str(msg).split())}", file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# subcommands
# ---------------------------------------------------------------------------------------------


def cmd_build(args: argparse.Namespace) -> int:
    try:
        from cosim.build import FMU_SPECS, build_fmus
    except ImportError as exc:
        raise UsageError(f"the FMU builder is not available: {exc}") from None
    from .scenarios.schema import PROJECT_ROOT

    if args.config is not None or args.name is not None:
        return _build_for_config(args, PROJECT_ROOT)
    unknown = [w for w in args.which if w not in FMU_SPECS]
    if unknown:
        raise UsageError(f"unknown FMU '{unknown[0]}' (known: {', '.join(sorted(FMU_SPECS))})")
    which = tuple(args.which) or tuple(FMU_SPECS)
    out = Path(args.out) if args.out is not None else PROJECT_ROOT / "dist"
    try:
        built = build_fmus(out, which)
    except Exception as exc:  # a build failure is not a usage error: exit 1, one line
        _err(f"build failed: {exc}")
        return EXIT_FAILED
    for name in which:
        print(f"{name}: {built[name]}" if name in built else f"{name}: skipped (no sources yet)")
    return EXIT_OK


def _build_for_config(args: argparse.Namespace, root: Path) -> int:
    """``nfbc build --config FILE.toml [--name NAME]``: a controller FMU for that configuration."""
    from cosim.build import build_config_controller, config_controller_spec
    from fmu_src.core.errors import ConfigError

    if args.config is None:
        raise UsageError("--name names the FMU built for --config FILE.toml; give --config")
    if args.which:
        raise UsageError("--config builds one controller FMU; do not name FMUs with it")
    path = Path(args.config)
    if not path.is_file():
        raise UsageError(f"--config {path}: no such file")
    try:
        config_controller_spec(path, args.name)       # the file and the name, checked first
    except (ConfigError, ValueError) as exc:
        raise UsageError(f"--config {path}: {exc}") from None
    out = Path(args.out) if args.out is not None else root / "dist"
    try:
        built = build_config_controller(path, out, args.name)
    except Exception as exc:
        _err(f"build failed: {exc}")
        return EXIT_FAILED
    print(f"controller for {path.name}: {built}")
    return EXIT_OK


def cmd_fmu_python(args: argparse.Namespace) -> int:
    """``nfbc fmu-python``: show or change the Python an FMU's binary starts in a C host."""
    from .fmi_binary import CONFIG_NAME, BinaryError, repoint, write_config

    python = args.python or sys.executable
    if args.write is not None:
        if args.fmus:
            raise UsageError("--write FILE writes a configuration file; do not name FMUs with it")
        try:
            print(f"wrote {write_config(args.write, python)} (use it with "
                  f"NFBC_FMU_PYTHON={Path(args.write).resolve()})")
        except BinaryError as exc:
            raise UsageError(str(exc)) from None
        return EXIT_OK
    if not args.fmus:
        raise UsageError("name the FMU(s) to re-point, or --write FILE")
    for fmu in map(Path, args.fmus):
        if not fmu.is_file():
            raise UsageError(f"{fmu}: no such file")
        if args.show:
            import zipfile

            with zipfile.ZipFile(fmu) as z:
                cfgs = [n for n in z.namelist() if n.endswith(f"resources/{CONFIG_NAME}")]
                if not cfgs:
                    raise UsageError(f"{fmu}: no resources/{CONFIG_NAME} (not built by nfbc)")
                for name in cfgs:
                    print(f"{fmu}: {name}")
                    print("".join(f"  {line}\n" for line in z.read(name).decode().splitlines()
                                  if line and not line.startswith("#")), end="")
            continue
        try:
            for line in repoint(fmu, python, allow_missing=args.allow_missing):
                print(line)
        except BinaryError as exc:
            raise UsageError(f"{fmu}: {exc}") from None
    return EXIT_OK


def cmd_list(args: argparse.Namespace) -> int:
    from .scenarios.schema import list_scenarios

    items = list_scenarios()
    width = max((len(n) for n, _ in items), default=0)
    for name, desc in items:
        print(f"{name:<{width}}  {desc}".rstrip())
    return EXIT_OK


def cmd_validate(args: argparse.Namespace) -> int:
    from .scenarios.fmu_files import read_model
    from .scenarios.schema import DEFAULT_FMUS, PROJECT_ROOT, ScenarioError

    paths = [Path(p) for p in args.fmus] or [PROJECT_ROOT / p for p in DEFAULT_FMUS.values()]
    for p in paths:  # broken files are input errors, reported before any validation output
        try:
            read_model(p)
        except ScenarioError as exc:
            raise UsageError(str(exc)) from None
    from fmpy.validation import validate_fmu

    bad = 0
    for p in paths:
        problems = validate_fmu(str(p))
        if problems:
            bad += 1
            for prob in problems:
                print(f"{p}: {' '.join(str(prob).split())}")
        else:
            print(f"{p}: ok")
    return EXIT_FAILED if bad else EXIT_OK


class _StopBetweenSteps:
    """SIGINT and SIGTERM during a run: note the signal, stop at the next step boundary.

    A KeyboardInterrupt raised straight from a signal handler lands wherever the main thread
    executes Python code, and in a co-simulation of pythonfmu FMUs that is mostly inside an FMU's
    ``do_step``: pythonfmu 0.7.0 turns it into fmi2Fatal and the run ended as an FMU failure
    ("fmi2DoStep returned fatal ... KeyboardInterrupt"), not as an interrupted run. Here the handler
    only records the signal; :meth:`check`, called by the master between two steps (the progress
    hook), raises the KeyboardInterrupt the master turns into status ``interrupted``. A second
    signal raises at once. Signals ignored at startup (``nohup``, ``cmd &`` without job control)
    stay ignored.
    """

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def _handler(self, signum: int, _frame: object) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum

    def check(self) -> None:
        if self.received is not None:
            raise KeyboardInterrupt

    def __enter__(self) -> "_StopBetweenSteps":
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread():
            return self
        for name in self.SIGNALS:
            sig = getattr(signal, name, None)
            if sig is None or signal.getsignal(sig) is signal.SIG_IGN:
                continue
            self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()


BAR_DELAY = 2.0   # [s] a run's progress bar is shown once the run has taken that long


class _LateBar:
    """tqdm's progress bar of a run, made once the run has taken :data:`BAR_DELAY` seconds, so
    that a shorter run neither shows nor imports it (tqdm's import alone takes tens of ms).
    tqdm is optional: without it, no bar."""

    def __init__(self, total: int, desc: str):
        import time

        self._clock = time.monotonic
        self.total, self.desc = total, desc
        self.shown_after = self._clock() + BAR_DELAY
        self.bar = None

    def update_to(self, k: int) -> None:
        if self.bar is None:
            if self.shown_after is None or self._clock() < self.shown_after:
                return
            try:
                from tqdm import tqdm
            except ImportError:
                self.shown_after = None          # never: no tqdm
                return
            self.bar = tqdm(total=self.total, initial=k, desc=self.desc, unit="step",
                            mininterval=0.5, miniters=50, leave=False, file=sys.stderr,
                            dynamic_ncols=True)
        self.bar.update(k - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_run(args: argparse.Namespace) -> int:
    if args.no_figures:
        return _run(args)
    from .engine.figure_process import FigureProcess

    try:  # imports matplotlib on the other core while the run steps; make_figures hands it the run
        figures = FigureProcess()
    except OSError:
        return _run(args)
    with figures:
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from .scenarios.binding import bind
    from .scenarios.schema import load_scenario, parse_set, with_overrides

    sc = load_scenario(args.scenario)
    sets = [parse_set(s) for s in args.set or ()]
    algorithm = args.algorithm
    if args.engine == "libcosim":
        if algorithm == "gauss-seidel":
            raise UsageError("the libcosim engine steps Jacobi-style; use --algorithm jacobi "
                             "(or the fmpy engine)")
        algorithm = "jacobi"
    sc = with_overrides(sc, sets, stop_time=args.stop_time, algorithm=algorithm, step=args.step)
    plan = bind(sc)
    from .engine.run import run

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    bar = None if args.quiet else _LateBar(sc.n_steps, sc.name)
    stop = _StopBetweenSteps()

    def progress(k: int, n: int) -> None:
        stop.check()
        if bar is not None:
            bar.update_to(k)

    try:
        with stop:
            outcome, summary = run(plan, out, engine=args.engine, progress=progress)
    finally:
        if bar is not None:
            bar.close()

    if outcome.status == "ok" and not args.no_figures:
        _figures(out, args.quiet)
    if not args.quiet or outcome.status != "ok":
        _report(summary, out, quiet=args.quiet)
    if outcome.status == "ok":
        return EXIT_OK
    if outcome.status == "interrupted":
        return EXIT_INTERRUPTED
    return EXIT_FAILED


def cmd_compare(args: argparse.Namespace) -> int:
    from .compare import compare
    from .scenarios.controllers import CONTROLLERS
    from .scenarios.schema import load_scenario, parse_set, with_overrides

    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    if not names:
        raise UsageError("--controllers is empty (known: " + ", ".join(CONTROLLERS) + ")")
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown:
        raise UsageError(f"unknown controller '{unknown[0]}' (known: {', '.join(CONTROLLERS)})")
    sc = load_scenario(args.scenario)
    sets = [parse_set(s) for s in args.set or ()]
    sc = with_overrides(sc, sets, stop_time=args.stop_time,
                        algorithm="jacobi" if args.engine == "libcosim" else None)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory")
    result = compare(sc, names, out, engine=args.engine, figures=not args.no_figures,
                     log=None if args.quiet else print)
    failed = [r for r in result["rows"] if r["status"] != "ok"]
    for r in failed:
        _err(f"{r['controller']}: run {r['status']}: {r['message']}")
    if not args.quiet:
        print(f"results in {out}/ (comparison.md, comparison.csv"
              + (", comparison.png" if not args.no_figures else "") + ", <controller>/result.csv)")
    return EXIT_FAILED if failed else EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    import signal

    from .study.execution import run_study
    from .study.schema import load_study

    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers sizes the local cluster; with --scheduler the cluster "
                         "has the workers it has")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    study = load_study(args.study)

    def on_term(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt  # a terminated study keeps its finished runs, as for Ctrl-C

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        agg = run_study(study, Path(args.out), scheduler=args.scheduler, workers=args.workers,
                        resume=args.resume, stop_time=args.stop_time, progress=not args.quiet,
                        figures=not args.no_figures,
                        log=None if args.quiet else (lambda s: print(s, flush=True)))
    finally:
        signal.signal(signal.SIGTERM, previous)
    counts = ", ".join(f"{n} {s}" for s, n in agg["status_counts"].items() if n)
    line = f"{agg['study']}: {agg['finished']} of {agg['runs']} runs ({counts or 'none'})"
    m = agg["metrics"].get(agg["metric"], {})
    if m.get("n"):
        line += (f"; {agg['metric']} median {m['p50']:.4g}, p95 {m['p95']:.4g}, "
                 f"worst {m['max']:.4g}")
    anchor = agg.get("anchor")
    if anchor:
        a = anchor["metrics"].get(agg["metric"], {})
        ratio = anchor["ratio"].get(agg["metric"], {}).get("p95")
        line += (f"; anchor {anchor['controller']}: {anchor['status_counts']['ok']} of "
                 f"{anchor['finished']} ok" + (f", p95 {a['p95']:.4g} (ratio {ratio:.3g})"
                                              if a.get("n") and ratio is not None else ""))
    if not args.quiet:
        print(line)
        print(f"results in {args.out}/ (runs.csv, study.json"
              + "".join(f", {f}" for f in agg.get("figures", [])) + ")")
    return EXIT_OK


def _figures(out: Path, quiet: bool) -> None:
    try:
        from cosim.engine.figures import make_figures

        make_figures(out)  # (no matplotlib: an ImportError naming it, from the figure process)
    except ImportError as exc:
        if not quiet and getattr(exc, "name", None) != "cosim.engine.figures":
            print(f"nfbc: figures skipped: {' '.join(str(exc).split())}", file=sys.stderr)


def _fmt(x: object, unit: str = "") -> str:
    return "n/a" if x is None else f"{x:.4g}{unit}"


def _report(summary: dict, out: Path, quiet: bool) -> None:
    status = summary["status"]
    if status != "ok":
        _err(f"run {status}: {summary.get('message')}")
        print(f"nfbc: {summary['rows']} rows kept in {out / 'result.csv'}", file=sys.stderr)
        return
    m = summary.get("metrics", {})
    line = (f"{summary['scenario']}: ok, {summary['rows']} rows, "
            f"wall {summary['wall_time_s']:.2f} s (x{_fmt(summary['real_time_factor'])} real time)")
    if "rms_e" in m:
        rec = ", ".join(_fmt(r["recovery_s"], " s") for r in m.get("recovery", []))
        line += (f"; RMS e {_fmt(m['rms_e'])} rad, max |e| {_fmt(m['max_abs_e'])} rad, "
                 f"max |u| {_fmt(m['max_abs_u'])}, chatter {_fmt(m['chatter_rms_du'])}")
        if rec:
            line += f", recovery {rec}"
    print(line)
    print(f"results in {out}/ (result.csv, summary.json)")


# ---------------------------------------------------------------------------------------------
# parser and entry point
# ---------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for every broken input
        _err(f"{message} (see `{self.prog} --help`)")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nfbc", description="Neuro-fuzzy backstepping controller: FMUs and "
                                         "co-simulation")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    b = sub.add_parser("build", help="build the FMUs into dist/ (plants, controller, baselines), "
                                     "or a controller for one configuration (--config)")
    b.add_argument("--out", default=None,
                   help="output directory (default: dist/ in the project, where the scenarios "
                        "look for the FMUs)")
    b.add_argument("which", nargs="*", help="FMUs to build: plant, controller, dc_motor, pid, "
                                            "exact (default: all)")
    b.add_argument("--config", default=None, metavar="FILE.toml",
                   help="build one controller FMU for this configuration file (its default "
                        "config, variables sized by its m)")
    b.add_argument("--name", default=None, metavar="NAME",
                   help="model identifier of the --config FMU (default: from the "
                        "configuration's name, e.g. DcMotorArmController)")
    b.set_defaults(execute=cmd_build)

    fp = sub.add_parser("fmu-python", help="point built FMUs at another Python for C/C++ hosts "
                                           "(rewrites resources/python.cfg)")
    fp.add_argument("fmus", nargs="*", metavar="FMU")
    fp.add_argument("--python", default=None, metavar="PATH",
                    help="the interpreter (default: the one running nfbc); it needs a shared "
                         "libpython and the FMU's requirements (numpy, scipy)")
    fp.add_argument("--show", action="store_true", help="print the FMUs' current settings")
    fp.add_argument("--write", default=None, metavar="FILE",
                    help="write a configuration file for NFBC_FMU_PYTHON instead")
    fp.add_argument("--allow-missing", action="store_true",
                    help="re-point even if the interpreter lacks a required package")
    fp.set_defaults(execute=cmd_fmu_python)

    ls = sub.add_parser("list", help="list the scenarios in cosim/scenarios/")
    ls.set_defaults(execute=cmd_list)

    v = sub.add_parser("validate", help="run FMPy's validation on FMUs (default: dist/*)")
    v.add_argument("fmus", nargs="*", metavar="FMU")
    v.set_defaults(execute=cmd_validate)

    r = sub.add_parser("run", help="run a scenario (name from cosim/scenarios/ or a .toml path)")
    r.add_argument("scenario", metavar="SCENARIO|FILE.toml")
    r.add_argument("--out", required=True, metavar="DIR", help="run directory")
    r.add_argument("--engine", choices=("fmpy", "libcosim"), default="fmpy")
    r.add_argument("--algorithm", choices=("gauss-seidel", "jacobi"), default=None,
                   help="stepping order (default: the scenario's, gauss-seidel)")
    r.add_argument("--set", action="append", metavar="INSTANCE.VAR=VALUE",
                   help="override a start value (repeatable)")
    r.add_argument("--stop-time", type=float, default=None, metavar="T")
    r.add_argument("--step", type=float, default=None, metavar="H",
                   help="communication step (default: the scenario's); a sampled controller "
                        "in a loop needs H = T/n of its sample period T (e.g. --step 0.001 "
                        "with T = 0.01, or --set controller.T=0.001 --step 0.001)")
    r.add_argument("--quiet", action="store_true", help="no progress bar, no report on success")
    r.add_argument("--no-figures", action="store_true", help="do not call cosim.engine.figures")
    r.set_defaults(execute=cmd_run)

    c = sub.add_parser("compare", help="run a scenario with several controller FMUs (nfbc, pid, "
                                       "exact) and tabulate the metrics")
    c.add_argument("scenario", metavar="SCENARIO|FILE.toml")
    c.add_argument("--controllers", default="nfbc,pid,exact", metavar="LIST",
                   help="comma-separated: nfbc, pid, exact (default: all three)")
    c.add_argument("--out", required=True, metavar="DIR", help="comparison directory")
    c.add_argument("--engine", choices=("fmpy", "libcosim"), default="fmpy")
    c.add_argument("--set", action="append", metavar="INSTANCE.VAR=VALUE",
                   help="override a start value for every controller's run (repeatable)")
    c.add_argument("--stop-time", type=float, default=None, metavar="T")
    c.add_argument("--quiet", action="store_true", help="no report on success")
    c.add_argument("--no-figures", action="store_true", help="no comparison.png")
    c.set_defaults(execute=cmd_compare)

    s = sub.add_parser("sweep", help="run a study (grid / Monte Carlo over a scenario) on "
                                     "dask.distributed (see docs/sweeps.md)")
    s.add_argument("study", metavar="STUDY|FILE.toml",
                   help="a name from cosim/studies/ or a path to a study file")
    s.add_argument("--out", required=True, metavar="DIR", help="study directory")
    s.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="existing Dask scheduler, e.g. tcp://host:8786 (default: a local "
                        "cluster of worker processes)")
    s.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    s.add_argument("--resume", action="store_true",
                   help="continue the study in DIR, skipping its finished runs")
    s.add_argument("--stop-time", type=float, default=None, metavar="T",
                   help="override the study's stop time")
    s.add_argument("--quiet", action="store_true", help="no progress bar, no report")
    s.add_argument("--no-figures", action="store_true", help="no heat map / histogram")
    s.set_defaults(execute=cmd_sweep)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .scenarios.schema import ScenarioError

    try:
        return int(args.execute(args))
    except (ScenarioError, UsageError) as exc:
        _err(exc)
        return EXIT_USAGE
    except KeyboardInterrupt:
        _err("interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK
    except OSError as exc:  # e.g. an unwritable --out directory
        _err(exc)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
