"""The process :class:`cosim.engine.figure_process.FigureProcess` starts: it prepares the figures
while the run steps, then draws the run directory it is sent (protocol: that module)."""
from __future__ import annotations

import json
import os
import signal
import sys

__all__ = ["main"]


def _request_waiting() -> bool:
    """Whether standard input has data or has ended (the run directory, or the parent is gone)."""
    if os.name != "posix":
        return False
    import select

    return bool(select.select([sys.stdin.buffer], [], [], 0)[0])


def _cores() -> int:
    """2 when this process may run on two cores or more (the drawing then forks), else 1."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 1
    return 2 if n >= 2 else 1


def main() -> int:
    """Prepare while the run steps; then draw the run directory sent on standard input."""
    if hasattr(signal, "SIGINT"):
        signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent decides what a Ctrl-C ends
    missing = None
    try:
        from cosim.engine import figures

        for _ in figures.prepare():
            if _request_waiting():
                break
    except ImportError as exc:                  # no matplotlib: say so when asked to draw
        missing = exc
    line = sys.stdin.buffer.readline()
    if not line.strip():
        return 0                                # nothing to draw, or the parent is gone
    run_dir = json.loads(line)["run_dir"]
    if missing is not None:
        answer = {"skipped": " ".join(str(missing).split()), "module": missing.name}
    else:
        try:
            paths = figures.make_figures(run_dir, processes=_cores())
        except OSError as exc:            # a file of the run: the parent raises it as its own
            answer = {"oserror": " ".join(str(exc).split())}
        else:
            answer = {"figures": [str(p) for p in paths]}
    sys.stdout.write(json.dumps(answer) + "\n")
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
