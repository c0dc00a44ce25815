"""The runs of a study: grid points times samples, each sample drawn from its own seed, each run
named by a stable id; the nominal values of relative quantities."""
from __future__ import annotations

import hashlib
import itertools
import math
import zlib
from collections import Counter
from dataclasses import dataclass, replace
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..scenarios.fmu_files import read_model
from ..scenarios.schema import Scenario
from .records import canonical
from .schema import Draw, Study, StudyError, fault_target

__all__ = ["RunSpec", "run_id", "draw_value", "expand", "nominal_values"]


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: the varied values (actual values, relative ones already scaled)."""

    run_id: str
    index: int
    grid_index: tuple[int, ...]
    sample: int | None
    values: tuple[tuple[str, Any], ...]
    controller: str = "nfbc"  # "nfbc" (the scenario's own) or the study's anchor

    @property
    def value_map(self) -> dict[str, Any]:
        return dict(self.values)



def run_id(values: Sequence[tuple[str, Any]], sample: int | None) -> str:
    """Stable id of a run: a digest of its varied values (repr-exact) and its sample index."""
    body = canonical({"values": sorted([n, v] for n, v in values), "sample": sample})
    return hashlib.sha256(body.encode()).hexdigest()[:12]


def draw_value(draw: Draw, seed: int, sample: int, nominal: float | None = None) -> Any:
    """Sample ``sample`` of ``draw``: a function of ``(seed, sample, draw.name)`` only."""
    ss = np.random.SeedSequence(entropy=seed, spawn_key=(sample, zlib.crc32(draw.name.encode())))
    rng = np.random.default_rng(ss)
    a, *rest = draw.params + (None,)
    b = rest[0]
    if draw.kind == "uniform":
        x = float(rng.uniform(a, b))
    elif draw.kind == "normal":
        x = float(rng.normal(a, b))
    elif draw.kind == "loguniform":
        x = float(math.exp(rng.uniform(math.log(a), math.log(b))))
    elif draw.kind in ("integers", "seed"):
        return int(rng.integers(a, b, endpoint=True))
    elif draw.kind == "choice":
        return draw.params[int(rng.integers(len(draw.params)))]
    else:  # pragma: no cover - parse_study admits no other kind
        raise ValueError(draw.kind)
    if draw.relative:
        if nominal is None:
            raise StudyError(f"'{draw.name}' is relative but has no nominal value")
        x *= nominal
    return x


def expand(study: Study, nominal: Mapping[str, float]) -> list[RunSpec]:
    """Every run of ``study`` in order (grid points, last axis fastest, then samples).

    ``nominal`` maps each relative quantity to its nominal value (:func:`nominal_values`).
    """
    for n in study.relative:
        if n not in nominal:
            raise StudyError(f"'{n}' is relative but has no nominal value")
    axes = [[(a.name, v * nominal[a.name] if a.relative else v) for v in a.values]
            for a in study.grid]
    samples = range(study.samples) if study.samples is not None else [None]
    runs = []
    for gidx in itertools.product(*(range(len(a.values)) for a in study.grid)):
        point = [axes[i][j] for i, j in enumerate(gidx)]
        for s in samples:
            drawn = [(d.name, draw_value(d, study.seed, s, nominal.get(d.name)))
                     for d in study.draws] if s is not None else []
            values = tuple(point + drawn)
            runs.append(RunSpec(run_id(values, s), len(runs), tuple(gidx), s, values))
    if study.anchor:  # the same samples again with the anchor controller
        for r in list(runs):
            rid = run_id(r.values + (("controller", study.anchor),), r.sample)
            runs.append(replace(r, run_id=rid, index=len(runs), controller=study.anchor))
    ids = Counter(r.run_id for r in runs)
    dup = next((i for i, c in ids.items() if c > 1), None)
    if dup is not None:  # pragma: no cover - distinct grid values and sample indices
        raise StudyError(f"two runs of the study have the same id {dup}")
    return runs


def nominal_values(scenario: Scenario, names: Iterable[str]) -> dict[str, float]:
    """Nominal value of each ``instance.variable``: the scenario's start value, else the FMU's.

    Raises :class:`StudyError` for a name with no numeric nominal value.
    """

    start = {f"{i}.{v}": x for (i, v), x in scenario.start}
    models: dict[str, Any] = {}
    out = {}
    for name in names:
        ft = fault_target(name)
        if ft is not None:
            if ft[0] >= len(scenario.faults):
                raise StudyError(f"'{name}': the scenario has {len(scenario.faults)} fault(s)")
            x = getattr(scenario.faults[ft[0]], ft[1])
        elif name in start:
            x = start[name]
        else:
            inst, _, var = name.partition(".")
            spec = next((f for f in scenario.fmus if f.name == inst), None)
            if spec is None:
                raise StudyError(f"'{name}': the scenario has no instance '{inst}'")
            if inst not in models:
                models[inst] = read_model(spec.path, inst)
            v = next((v for v in models[inst].md.modelVariables if v.name == var), None)
            if v is None:
                raise StudyError(f"'{name}': {spec.path.name} has no variable '{var}'")
            x = v.start
        try:
            xf = float(x)
        except (TypeError, ValueError):
            xf = math.nan
        if isinstance(x, bool) or not math.isfinite(xf):
            raise StudyError(f"'{name}' has no finite numeric nominal value ({x!r}); give "
                             "absolute values instead of relative ones")
        out[name] = xf
    return out
