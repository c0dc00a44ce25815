"""A study resolved against its base scenario and FMUs before anything runs (client side, no
Dask): the runs, their tasks, the fingerprint that guards ``--resume``."""
from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

from ..scenarios.binding import bind, fits
from ..scenarios.controllers import CONTROLLERS, for_controller
from ..scenarios.fmu_files import read_model
from ..scenarios.schema import (
    PROJECT_ROOT,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    with_overrides,
)
from .expansion import RunSpec, expand, nominal_values
from .records import canonical, finite, plain, sha256_bytes
from .schema import Study, StudyError, fault_target
from .worker import RunTask

__all__ = ["Prepared", "base_scenario", "anchor_fmu_path", "prepare"]


@dataclass
class Prepared:
    """A study resolved against its base scenario and FMUs, ready to run."""

    study: Study
    base: Scenario
    runs: list[RunSpec]
    nominal: dict[str, float]
    fmu_sha: dict[str, str]  # instance -> sha256
    fmu_files: dict[str, Path]  # sha256 -> client-side path
    fingerprint: str
    manifest: dict[str, Any]
    anchor_fmu: Path | None = None  # the anchor controller's FMU (client side)
    anchor_sha: str | None = None

    def task(self, spec: RunSpec) -> RunTask:
        items = self.study.fixed + spec.values
        sets = [(tuple(n.split(".", 1)), v) for n, v in items if fault_target(n) is None]
        sc = with_overrides(self.base, sets)
        faults = list(sc.faults)
        for n, v in items:
            ft = fault_target(n)
            if ft is not None:
                faults[ft[0]] = replace(faults[ft[0]], **{ft[1]: v})
        sc = replace(sc, faults=tuple(faults))
        sha = dict(self.fmu_sha)
        if spec.controller != "nfbc":
            try:
                sc, _ = for_controller(sc, CONTROLLERS[spec.controller], fmu_path=self.anchor_fmu)
            except ScenarioError as exc:
                raise StudyError(f"{self.study.name}: anchor '{spec.controller}': {exc}") from None
            sha["controller"] = self.anchor_sha
        return RunTask(spec, sc, self.study.engine, self.study.timeout, self.study.divergence,
                       tuple(sha.items()))


def _check_fault_value(name: str, field_: str, v: Any, where: str) -> None:
    if field_ == "noise_std":
        ok = finite(v) and v >= 0
        rule = "a number >= 0"
    else:
        ok = isinstance(v, int) and not isinstance(v, bool) and v >= 0
        rule = "an integer >= 0"
    if not ok:
        raise StudyError(f"'{name}' must be {rule}; {where} gets {v!r}")


def _check_value_types(plan: Any, study: Study, runs: Sequence[RunSpec]) -> None:
    refs = {r.qualified: r for r, _ in plan.start}
    for name, v in study.fixed:
        ft = fault_target(name)
        if ft is not None:
            _check_fault_value(name, ft[1], v, "[set]")
    for name in study.varied:
        ft = fault_target(name)
        if ft is not None:
            for spec in runs:
                _check_fault_value(name, ft[1], spec.value_map[name], f"run {spec.index}")
            continue
        ref = refs[name]
        for spec in runs:
            v = spec.value_map[name]
            if not fits(ref.type, v):
                raise StudyError(f"'{name}' is {ref.type}, so its values must match; run "
                                 f"{spec.index} gets {v!r}")


def base_scenario(study: Study, root: Path | None = None,
                  stop_time: float | None = None) -> Scenario:
    """The study's base scenario with its stop time (``stop_time`` wins) and engine's algorithm;
    FMU paths relative to ``root`` (default: the project). Checks that the FMU files are FMUs."""

    base = load_scenario(study.scenario, root=root)
    if study.faults:  # validated by the scenario module, against the base's connections
        data = tomllib.loads(Path(study.scenario).read_text(encoding="utf-8"))
        data["faults"] = list(data.get("faults", [])) + [dict(f) for f in study.faults]
        ctx = study.source.name if study.source is not None else study.name
        try:
            base = parse_scenario(data, name=base.name, source=base.source, root=root)
        except ScenarioError as exc:
            raise StudyError(f"{ctx}: [[faults]]: {exc}") from None
    if base.faults and study.engine != "fmpy":
        raise StudyError(f"{study.name}: sensor faults are injected by the fmpy engine only")
    n_faults = len(base.faults)
    for name in study.varied + tuple(n for n, _ in study.fixed):
        ft = fault_target(name)
        if ft is not None and ft[0] >= n_faults:
            raise StudyError(f"{study.name}: '{name}': the scenario has {n_faults} fault(s) "
                             "(faults[0] is the first; add [[faults]] to the study)")
    st = stop_time if stop_time is not None else study.stop_time
    algorithm = "jacobi" if study.engine == "libcosim" else None
    try:
        base = with_overrides(base, stop_time=st, algorithm=algorithm, step=study.step)
    except ScenarioError as exc:
        raise StudyError(f"{study.name}: {exc}") from None
    for f in base.fmus:  # one-line errors for missing or broken files, before any Dask
        read_model(f.path, f.name)
    return base


def anchor_fmu_path(study: Study, root: Path | None = None) -> Path | None:
    """The FMU of the study's anchor controller (``dist/...``, cosim.scenarios.controllers), or
    None."""
    if not study.anchor:
        return None
    path = Path(root or PROJECT_ROOT) / CONTROLLERS[study.anchor].fmu
    read_model(path, f"{study.anchor} anchor")   # a one-line error when it is missing
    return path


def prepare(study: Study, base: Scenario, anchor_fmu: Path | None = None) -> Prepared:
    """Expand the runs of ``study`` on ``base`` (:func:`base_scenario`), fingerprint the study,
    and check that its first run binds and every varied value fits its variable's type.
    ``anchor_fmu``: the anchor controller's FMU (default: :func:`anchor_fmu_path`)."""

    algorithm = "jacobi" if study.engine == "libcosim" else None
    nominal = nominal_values(base, study.relative)
    runs = expand(study, nominal)
    fmu_sha, files = {}, {}
    for f in base.fmus:
        sha = sha256_bytes(Path(f.path).read_bytes())
        fmu_sha[f.name] = sha
        files[sha] = Path(f.path)
    prep = Prepared(study, base, runs, nominal, fmu_sha, files, "", {})
    if study.anchor:
        path = Path(anchor_fmu) if anchor_fmu is not None else anchor_fmu_path(study)
        prep.anchor_fmu, prep.anchor_sha = path, sha256_bytes(path.read_bytes())
        files[prep.anchor_sha] = path
        bind(prep.task(next(r for r in runs if r.controller != "nfbc")).scenario, algorithm)
    first = prep.task(runs[0])
    plan = bind(first.scenario, algorithm)
    _check_value_types(plan, study, runs)
    scenario_text = Path(study.scenario).read_text(encoding="utf-8")
    ident = {
        "scenario_sha256": sha256_bytes(scenario_text.encode()),
        "stop_time": base.stop_time,
        "engine": study.engine,
        "fixed": [[n, v] for n, v in study.fixed],
        "divergence": [study.divergence.max_abs_e, study.divergence.max_abs_y],
        "faults": [plain(dataclasses.asdict(f)) for f in base.faults],
        **({"step": study.step} if study.step is not None else {}),
        "fmus": fmu_sha,
        "anchor": [study.anchor, prep.anchor_sha] if study.anchor else None,
    }
    prep.fingerprint = sha256_bytes(canonical(ident).encode())[:16]
    prep.manifest = {
        "study": study.name,
        "study_file": str(study.source) if study.source else None,
        "study_text": (study.source.read_text(encoding="utf-8") if study.source else None),
        "fingerprint": prep.fingerprint,
        "identity": ident,
        "scenario_file": str(study.scenario),
        "fmu_files": {inst: str(files[sha]) for inst, sha in fmu_sha.items()},
        "fmu_sources": {f.name: str(f.path) for f in base.fmus},
        "nominal": nominal,
        "runs": len(runs),
    }
    return prep
