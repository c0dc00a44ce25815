"""What every engine shares: the outcome of a run, its failure, the progress hook, FMI status names.

:mod:`cosim.engine.fmpy_engine` and :mod:`cosim.engine.libcosim_engine` both return a
:class:`RunOutcome` and raise :class:`RunFailure` from their stepping; :mod:`cosim.engine.run`
turns either into ``summary.json`` and ``messages.log``. This module imports nothing of the project.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = ["STATUS", "FMI2_ERROR", "FMI2_FATAL", "Progress", "RunFailure", "RunOutcome",
           "one_line", "status_label", "write_messages"]

STATUS = ["ok", "warning", "discard", "error", "fatal", "pending"]
FMI2_ERROR, FMI2_FATAL = 3, 4

Progress = Callable[[int, int], None]


class RunFailure(Exception):
    """An FMU failed during the run; ``str()`` is a one-line report."""

    def __init__(self, instance: str | None, function: str, status: int | None, time: float | None,
                 message: str):
        self.instance = instance
        self.function = function
        self.status = status
        self.time = time
        self.message = message
        label = STATUS[status] if status is not None and 0 <= status < len(STATUS) else "error"
        where = f"{instance}: " if instance else ""
        at = f" at t = {time:.10g}" if time is not None else ""
        detail = f": {message}" if message else ""
        super().__init__(f"{where}{function} returned {label}{at}{detail}")


@dataclass
class RunOutcome:
    """What an engine reports back to :func:`run`."""

    status: str = "ok"  # ok | error | interrupted
    message: str | None = None
    failed_instance: str | None = None
    steps_completed: int = 0
    messages: list[tuple[str, int, str, str]] = field(default_factory=list)

    def end(self, exc: "RunFailure | KeyboardInterrupt", n_steps: int) -> None:
        """Record how an engine's stepping ended early: a failure or an interruption."""
        if isinstance(exc, KeyboardInterrupt):
            self.status = "interrupted"
            self.message = f"interrupted after {self.steps_completed} of {n_steps} steps"
        else:
            self.status = "error"
            self.message = str(exc)
            self.failed_instance = exc.instance


def one_line(s: str) -> str:
    """``s`` on one line, runs of white space as one space."""
    return " ".join(str(s).split())


def status_label(status: int) -> str:
    """The FMI 2.0 name of a status code (the number itself if it is none)."""
    return STATUS[status] if 0 <= status < len(STATUS) else str(status)


def write_messages(out_dir: Path, messages: list[tuple[str, int, str, str]]) -> None:
    """``DIR/messages.log``: one line per logged message ``[status] instance category: text``."""
    if not messages:
        return
    with open(Path(out_dir) / "messages.log", "w", encoding="utf-8") as f:
        for inst, status, cat, txt in messages:
            f.write(f"[{status_label(status)}] {inst} {cat}: {one_line(txt)}\n")
