"""The Gauss-Seidel stepping order: which FMU of a connection steps first, and the topological order
of the instances under those edges."""
from __future__ import annotations

from typing import Any

from .schema import ScenarioError

__all__ = ["steps_before_consumers", "gauss_seidel_order"]


def steps_before_consumers(md: Any, var_name: str) -> bool:
    """Gauss-Seidel: must the FMU owning this output step before the FMUs it feeds?

    Yes if the output is ``discrete`` (a sampled value, computed by doStep at ``t_k`` and held
    over ``[t_k, t_(k+1))``, as a sampled-data controller's ``u``) or may depend directly on the
    FMU's inputs (no ModelStructure dependencies attribute means "depends on everything"). No if it
    is a continuous output declared free of input dependencies, or the FMU has no inputs at all
    (a plant's ``y``, a signal source): its consumers then read its value at ``t_k``, before it
    advances.
    """
    var = next((v for v in md.modelVariables if v.name == var_name), None)
    if var is not None and var.variability == "discrete":
        return True
    if not any(v.causality == "input" for v in md.modelVariables):
        return False
    for u in md.outputs:
        if u.variable is not None and u.variable.name == var_name:
            if u.dependencies is None:
                return True
            return any(d.causality == "input" for d in u.dependencies)
    return True


def gauss_seidel_order(names: list[str], edges: list[tuple[str, str]]) -> list[str]:
    """Topological order of ``names`` under ``edges`` (a before b); ties keep declaration order.

    Raises :class:`ScenarioError` naming the instances of a cycle if there is one.
    """
    succ = {n: set() for n in names}
    indeg = {n: 0 for n in names}
    for a, b in edges:
        if a != b and b not in succ[a]:
            succ[a].add(b)
            indeg[b] += 1
    order = []
    ready = [n for n in names if indeg[n] == 0]
    while ready:
        n = ready.pop(0)
        order.append(n)
        for m in names:  # declaration order
            if m in succ[n]:
                indeg[m] -= 1
                if indeg[m] == 0:
                    ready.append(m)
        ready.sort(key=names.index)
    if len(order) != len(names):
        loop = [n for n in names if n not in order]
        raise ScenarioError(
            "cannot derive a Gauss-Seidel order: in the loop through "
            f"{', '.join(loop)} no FMU is marked as stepping first (a discrete, sampled output) "
            "or last (a continuous output without input dependencies); state order = [...] "
            "in the scenario"
        )
    return order
