"""The master's prepared FMI calls: the FMU's own C functions, or FMPy's public wrappers when
FMPy logs the calls; the same values and the same failures either way."""
from __future__ import annotations

import pytest

from cosim.engine.algorithms import wiring
from cosim.engine.base import RunFailure
from cosim.engine.instance import Batch, FmuInstance, LogRouter
from cosim.scenarios.binding import bind
from cosim.scenarios.schema import load_scenario


@pytest.fixture(scope="module")
def plan(project_dist):
    return bind(load_scenario("paper-100s", root=project_dist("plant", "controller",
                                                               packages=True)))


def _started(plan, log_calls: list | None) -> FmuInstance:
    inst = FmuInstance("plant", plan.models["plant"], LogRouter([]))
    if log_calls is not None:
        inst.slave.fmiCallLogger = log_calls.append
    inst.instantiate()
    inst.slave.setupExperiment(startTime=0.0)
    inst.slave.enterInitializationMode()
    inst.slave.exitInitializationMode()
    inst.initialized = True
    return inst


@pytest.mark.parametrize("logged", [False, True])
def test_prepared_calls_give_the_values_and_failures_of_the_plain_ones(plan, logged):
    calls = [] if logged else None
    inst = _started(plan, calls)
    try:
        direct = inst._fmi_functions()
        assert (direct["fmi2GetReal"] == getattr(inst.slave, "fmi2GetReal")) is logged
        batch = wiring(plan).rec["plant"]
        (u,) = [b for _a, b in plan.connections if b.instance == "plant"]
        read, write, step = inst.reader(batch), inst.writer(Batch([u])), inst.stepper(0.01)
        for k in range(3):
            write([0.5 * k], 0.01 * k)
            assert inst.get(Batch([u])) == [0.5 * k]
            step(0.01 * k)
            got = read(0.01 * (k + 1))
            assert got == inst.get(batch) and all(type(v) is float for v in got)
        if logged:   # FMPy logged each prepared call
            assert {m.split("(")[0] for m in calls} >= {"fmi2GetReal", "fmi2SetReal",
                                                         "fmi2DoStep"}
        # a step of negative size is refused (fmi2Discard): the same RunFailure through either
        # path, with the message the FMU logged
        with pytest.raises(RunFailure) as failure:
            inst.stepper(-1.0)(0.03)
        assert failure.value.status == 2 and failure.value.function == "fmi2DoStep"
        assert "h must be finite and > 0" in str(failure.value)
    finally:
        inst.close()
