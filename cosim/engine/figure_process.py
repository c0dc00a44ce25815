"""The figures of a run drawn by a second process started with the run.

A new ``nfbc run`` process spends most of its figures' time importing matplotlib and loading its
fonts, none of which needs the run's data. :class:`FigureProcess` starts a Python process
(:mod:`cosim.engine.figure_worker`) beside the co-simulation: while the run steps on one core, it
imports matplotlib and runs :func:`cosim.engine.figures.prepare` on the other, one short step at
a time, then waits. Within the ``with`` block of a :class:`FigureProcess`,
:func:`cosim.engine.figures.make_figures` called with its default arguments hands the run
directory to that process and waits for the figures, which it draws in two processes (both
cores are free by then). A run that fails or is interrupted draws no figures (as before): leaving
the block ends the process, and the run directory keeps what the run wrote.

No stray process: the drawing process has its own process group (a Ctrl-C in the terminal
reaches ``nfbc`` alone, which then ends the group: the process and a child forked for the
drawing); and it watches its standard input, which ends when ``nfbc`` does, however it ends
(between two preparation steps and while waiting for the run directory; once drawing, it
finishes the figures and exits). Each figure is written to a temporary file and renamed, so an
interrupted drawing never leaves a truncated PNG.

The protocol on the process's pipes: the parent writes one JSON line ``{"run_dir": ...}`` (or
closes standard input: nothing to draw); the process answers one JSON line, ``{"figures":
[paths]}``, ``{"skipped": reason, "module": name}`` (matplotlib missing) or ``{"oserror": text}``
(a file of the run could not be read or written: raised in the parent as OSError, so ``nfbc``
reports it on one line as for an in-process drawing), and exits 0; any other failure exits 1 with
its traceback on standard error.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

__all__ = ["FigureProcess", "ProcessLost", "active"]

_ROOT = Path(__file__).resolve().parents[2]   # the folder holding the cosim package
_BOOT = ("import sys; sys.path.insert(0, sys.argv[1]); "
         "from cosim.engine.figure_worker import main; sys.exit(main())")
_ACTIVE: list["FigureProcess"] = []           # the processes whose `with` block runs


def active() -> "FigureProcess | None":
    """The figure process of the innermost running ``with`` block that has not drawn yet."""
    for process in reversed(_ACTIVE):
        if process.returncode is None:
            return process
    return None


class ProcessLost(RuntimeError):
    """The figure process ended before it was given a run to draw."""


class FigureProcess:
    """A figure-drawing process, started at once; a context manager that ends it on exit.

    Use::

        with FigureProcess():
            outcome, summary = run(plan, out)
            if outcome.status == "ok":
                make_figures(out)       # drawn by the process

    Raises OSError when the process cannot be started (make_figures then draws in-process).
    """

    def __init__(self) -> None:
        env = dict(os.environ)
        # one BLAS thread: the drawing multiplies a few small arrays, and its process forks
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        kwargs = {"start_new_session": True} if os.name == "posix" else {}
        self._proc = subprocess.Popen([sys.executable, "-c", _BOOT, str(_ROOT)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, env=env, **kwargs)

    @property
    def returncode(self) -> int | None:
        """The process's exit status once it has been waited for (drawn or closed), else None."""
        return self._proc.returncode

    def draw(self, run_dir) -> list[Path]:
        """Draw the figures of ``run_dir`` (a finished run) and return their paths.

        Raises ImportError (``name``: the missing module) when matplotlib is not installed;
        OSError when a file of the run cannot be read or written (the process's message);
        :class:`ProcessLost` when the process had ended before it was asked (the caller may
        draw in-process); RuntimeError, with the process's traceback, when the drawing fails.
        """
        proc = self._proc
        if proc.poll() is not None:
            _, err = proc.communicate()
            lines = err.decode(errors="replace").strip().splitlines()
            raise ProcessLost(f"the figure process ended early (exit status {proc.returncode})"
                              + (f": {lines[-1]}" if lines else ""))
        request = json.dumps({"run_dir": str(Path(run_dir).resolve())}) + "\n"
        out, err = proc.communicate(request.encode())   # (an ended process: stderr says why)
        err_text = err.decode(errors="replace")
        try:
            answer = json.loads(out.decode().strip().splitlines()[-1])
        except (IndexError, ValueError):
            answer = None
        if proc.returncode != 0 or not isinstance(answer, dict):
            raise RuntimeError(f"the figure process failed (exit status {proc.returncode}):\n"
                               f"{err_text.strip()}")
        if err_text:
            sys.stderr.write(err_text)          # its warnings, as an in-process drawing shows
        if "skipped" in answer:
            raise ImportError(answer["skipped"], name=answer.get("module"))
        if "oserror" in answer:
            raise OSError(answer["oserror"])
        return [Path(p) for p in answer["figures"]]

    def close(self) -> None:
        """End the process (and a child forked for the drawing) unless it has been waited for."""
        proc = self._proc
        if proc.returncode is not None:
            return
        if proc.poll() is None:
            try:
                if os.name == "posix":
                    os.killpg(proc.pid, signal.SIGKILL)   # its own group: it and its child
                else:
                    proc.kill()
            except ProcessLookupError:
                pass
        proc.communicate()

    def __enter__(self) -> "FigureProcess":
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.close()
        finally:
            _ACTIVE.remove(self)
