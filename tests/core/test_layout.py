"""The import layering of the controller and the plants: plant_model -> fmu_src (fmi, core), never
back; the FMI layer does not import the numerical core; no import cycle among their modules,
function-level (lazy) imports included."""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("fmu_src", "plant_model")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (REPO / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(REPO).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = f
    return mods


def _graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its body (lazy imports too)."""
    mods = _modules()
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        package = m if f.name == "__init__.py" else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")
                    parts = parts[:len(parts) - (node.level - 1)]
                    base = ".".join(parts + ([node.module] if node.module else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for t in targets:
                while t and t not in mods:
                    t = t.rpartition(".")[0]
                if t and t != m:
                    graph[m].add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_detector_finds_a_cycle_and_a_lazy_import_counts():
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
    graph = _graph()
    # config_file imports configs at the top, and stack imports the kernel loader under a name
    assert "fmu_src.core.configs" in graph["fmu_src.core.config_file"]
    assert "fmu_src.native" in graph["fmu_src.core.kernel"]


def test_no_import_cycle_and_the_layers_point_one_way():
    graph = _graph()
    assert _cycles(graph) == []
    back = sorted((a, b) for a, bs in graph.items() for b in bs
                  if a.startswith("fmu_src") and b.startswith("plant_model"))
    assert back == [], f"fmu_src imports plant_model: {back}"
    fmi_to_core = sorted((a, b) for a, bs in graph.items() for b in bs
                         if a.startswith("fmu_src.fmi.") and b.startswith("fmu_src.core"))
    assert fmi_to_core == [], f"the FMI layer imports the numerical core: {fmi_to_core}"
