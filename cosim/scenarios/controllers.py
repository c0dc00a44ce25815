"""Baseline controllers in a scenario: :data:`CONTROLLERS`, each an FMU with the ``y -> u``
interface of the adaptive controller, and :func:`for_controller`, the scenario rewritten for one.

``nfbc``   the scenario's own controller FMU (dist/NeuroFuzzyController.fmu in the shipped ones);
``pid``    dist/PidController.fmu, the PID baseline (fmu_src/pid_fmu.py, docs/baselines.md);
``exact``  dist/ExactModelController.fmu, the same observer and backstepping law with the plant's
           true model (plant_model/exact_fmu.py). It is *told the plant*: every start value and event
           the scenario applies to a parameter of the plant is applied to its copy of that parameter
           too, and its ``plant`` parameter is set from the plant FMU's model identifier.

The controller instance's FMU path is replaced; start values, events and recorded variables of the
controller instance that the replacement does not have (parameters only the adaptive controller
has, e.g. ``c[1]``, or outputs such as ``x_hat[1]`` for the PID) are dropped, and each dropped item
is listed in the notes. Used by ``nfbc compare`` (cosim.compare) and by a study's anchor.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from .fmu_files import read_model
from .schema import PROJECT_ROOT, FmuSpec, Scenario, ScenarioError

__all__ = ["CONTROLLERS", "TOLD_PLANTS", "INSTANCE", "Controller", "for_controller"]


@dataclass(frozen=True)
class Controller:
    """A controller of the comparison: its FMU (None: the scenario's own) and whether it is told
    the plant's parameters."""

    name: str
    fmu: str | None
    told: bool
    label: str


CONTROLLERS: dict[str, Controller] = {
    "nfbc": Controller("nfbc", None, False, "adaptive neuro-fuzzy backstepping (this project)"),
    "pid": Controller("pid", "dist/PidController.fmu", False,
                      "PID baseline (tuned, docs/baselines.md)"),
    "exact": Controller("exact", "dist/ExactModelController.fmu", True,
                        "exact-model backstepping (told the plant)"),
}

# Plant FMU model identifier -> value of the exact baseline's ``plant`` parameter; the baseline's
# copies of the plant parameters are named as the plant FMU's, with the prefix of
# plant_model.exact_fmu.PLANTS (tests/baselines check that the two agree).
TOLD_PLANTS = {"FlexibleJointPlant": "flexible_joint", "DcMotorArm": "dc_motor_arm"}
_TOLD_PREFIX = {"flexible_joint": "", "dc_motor_arm": "dc."}

INSTANCE = "controller"


def _plant_instance(sc: Scenario, instance: str) -> str | None:
    """The instance whose output feeds the controller's ``y`` input."""
    for c in sc.connections:
        if c.dst == (instance, "y"):
            return c.src[0]
    return None


def for_controller(sc: Scenario, ctrl: Controller, root: Path = PROJECT_ROOT,
                   fmu_path: Path | None = None, instance: str = INSTANCE
                   ) -> tuple[Scenario, list[str]]:
    """``sc`` rewritten to run with controller ``ctrl``, and notes on what was changed."""
    names = [f.name for f in sc.fmus]
    if instance not in names:
        raise ScenarioError(f"{sc.name}: no instance '{instance}' to replace (instances: "
                            f"{', '.join(names)})")
    if ctrl.fmu is None and fmu_path is None:
        return sc, []
    path = Path(fmu_path) if fmu_path is not None else root / ctrl.fmu
    model = read_model(path, f"{ctrl.name} controller")
    variables = {v.name: v for v in model.md.modelVariables}
    notes: list[str] = []

    def settable(var: str, during_run: bool) -> bool:
        v = variables.get(var)
        if v is None or v.causality not in ("parameter", "input"):
            return False
        return not during_run or v.causality == "input" or v.variability == "tunable"

    start = []
    for (inst, var), value in sc.start:
        if inst == instance and not settable(var, False):
            notes.append(f"start value {inst}.{var} = {value!r} dropped ({path.name} has no such "
                         "parameter)")
            continue
        start.append(((inst, var), value))
    events = []
    for ev in sc.events:
        inst, var = ev.target
        if inst == instance and not settable(var, True):
            notes.append(f"event at t = {ev.time:g} s setting {inst}.{var} dropped ({path.name} "
                         "has no such tunable parameter)")
            continue
        events.append(ev)

    if ctrl.told:
        plant = _plant_instance(sc, instance)
        plant_model = read_model(next(f.path for f in sc.fmus if f.name == plant), plant) \
            if plant is not None else None
        kind = TOLD_PLANTS.get(plant_model.model_identifier) if plant_model is not None else None
        if kind is None:
            raise ScenarioError(
                f"{sc.name}: the {ctrl.name} baseline has no model of the plant "
                f"{plant_model.model_identifier if plant_model else '(none feeds controller.y)'} "
                f"(known: {', '.join(sorted(TOLD_PLANTS))})")
        prefix = _TOLD_PREFIX[kind]
        plant_params = {v.name for v in plant_model.md.modelVariables
                        if v.causality == "parameter" and v.type == "Real"}
        start.append(((instance, "plant"), kind))
        notes.append(f"{instance}.plant = {kind!r} (from {plant_model.model_identifier})")
        for (inst, var), value in list(sc.start):
            if inst == plant and var in plant_params and settable(prefix + var, False):
                start.append(((instance, prefix + var), value))
                notes.append(f"told: start value {instance}.{prefix}{var} = {value!r} "
                             f"(as {plant}.{var})")
        for ev in sc.events:
            inst, var = ev.target
            if inst == plant and var in plant_params and settable(prefix + var, True):
                events.append(replace(ev, target=(instance, prefix + var)))
                notes.append(f"told: event at t = {ev.time:g} s sets {instance}.{prefix}{var} = "
                             f"{ev.value!r} (as {plant}.{var})")
        events.sort(key=lambda e: e.time)

    rec = sc.record
    if rec.variables is not None:
        kept, dropped = [], []
        for inst, var in rec.variables:
            if inst == instance and var not in variables:
                dropped.append(var)
                continue
            kept.append((inst, var))
        if dropped:
            notes.append(f"not recorded ({path.name} has no such variable): "
                         + ", ".join(f"{instance}.{v}" for v in dropped))
        rec = replace(rec, variables=tuple(kept),
                      columns=tuple((q, c) for q, c in rec.columns if q in kept))
    fmus = tuple(FmuSpec(f.name, path) if f.name == instance else f for f in sc.fmus)
    return replace(sc, fmus=fmus, start=tuple(start), events=tuple(events), record=rec), notes
