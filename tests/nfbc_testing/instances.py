"""One FMPy co-simulation instance of an unpacked FMU, as the tests drive it.

:class:`Instance` keeps the instance's variables by name, the messages its FMU logged, and
whether a call returned fmi2Fatal: such an instance is never called again, not even by
``fmi2FreeInstance`` (FMI 2.0; docs/fmu-hosting.md): it leaks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from fmpy import fmi2
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave

FMI2_OK, FMI2_WARNING, FMI2_DISCARD, FMI2_ERROR, FMI2_FATAL = range(5)
ROOT = Path(__file__).resolve().parents[2]
_SETTERS = {"Real": ("setReal", float), "Integer": ("setInteger", int),
            "Boolean": ("setBoolean", bool), "String": ("setString", lambda value: value)}


@dataclass
class Instance:
    """One FMPy co-simulation instance, its variables by name and its captured log messages.

    md : the FMU's model description (``fmpy.read_model_description``)
    logs : ``(status, category, message)`` of each message the FMU logged
    min_status : the lowest status :meth:`messages` returns by default
    """

    fmu: FMU2Slave
    md: object
    logs: list[tuple[int, str, str]] = field(default_factory=list)
    _callbacks: object = None  # the ctypes callbacks must outlive the instance
    min_status: int = FMI2_OK
    fatal: bool = False
    freed: bool = False

    def __post_init__(self):
        self.variables = {v.name: v for v in self.md.modelVariables}

    @property
    def vr(self) -> dict[str, int]:
        return {n: v.valueReference for n, v in self.variables.items()}

    def call(self, name: str, *args):
        """``self.fmu.<name>(*args)``; an fmi2Fatal status is remembered before it is re-raised."""
        if self.fatal:
            raise AssertionError(f"{name} called after fmi2Fatal")
        try:
            return getattr(self.fmu, name)(*args)
        except FMICallException as exc:
            if exc.status == FMI2_FATAL:
                self.fatal = True
            raise

    def set_value(self, name: str, value) -> None:
        """Set one variable with the FMI setter of its type."""
        v = self.variables[name]
        setter, kind = _SETTERS[v.type]
        self.call(setter, [v.valueReference], [kind(value)])

    def set(self, **values) -> None:
        for name, value in values.items():
            self.set_value(name, value)

    def get(self, *names) -> list[float]:
        return self.call("getReal", [self.variables[n].valueReference for n in names])

    def initialize(self, start_time: float = 0.0, values: dict | None = None,
                   **start_values) -> None:
        """setupExperiment, then the start values (``values`` and keywords) set in initialization
        mode, then exitInitializationMode."""
        self.call("setupExperiment", None, start_time)
        self.call("enterInitializationMode")
        for name, value in {**(values or {}), **start_values}.items():
            self.set_value(name, value)
        self.call("exitInitializationMode")

    def messages(self, min_status: int | None = None) -> str:
        """The logged messages of status ``min_status`` (default: ``self.min_status``) or more."""
        floor = self.min_status if min_status is None else min_status
        return "\n".join(m for status, _, m in self.logs if status >= floor)

    def free(self) -> None:
        """fmi2FreeInstance unless the instance returned fmi2Fatal (then nothing is called)."""
        if not self.freed and not self.fatal:
            self.fmu.fmi2FreeInstance(self.fmu.component)
        self.freed = True


def instantiate(directory: str, md, name: str = "instance", logging_on: bool = True,
                min_status: int = FMI2_OK) -> Instance:
    """A new instance of the FMU unpacked in ``directory`` (its model description ``md``), with a
    logger that keeps the FMU's messages."""
    logs: list = []

    def logger(env, instance_name, status, category, message):
        text = message.decode("utf-8", "replace") if message else ""
        logs.append((status, (category or b"").decode(), text))

    callbacks = fmi2.fmi2CallbackFunctions()
    callbacks.logger = fmi2.fmi2CallbackLoggerTYPE(logger)
    callbacks.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(fmi2.calloc)
    callbacks.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(fmi2.free)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=directory,
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name)
    fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)
    return Instance(fmu, md, logs, callbacks, min_status)


def finite(values) -> bool:
    return all(math.isfinite(v) for v in values)
