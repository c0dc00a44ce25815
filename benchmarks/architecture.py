"""The import structure of the project's packages (``fmu_src``, ``plant_model``, ``cosim``), read
from their source with :mod:`ast` (nothing is imported).

Prints:

1. import cycles among the project's modules: every import statement counts, at module level, inside
   a function (lazy) or under ``if TYPE_CHECKING:``; relative imports are resolved against the
   importing module's package. ``from pkg import name`` is an edge to ``pkg.name`` when that is a
   module of the project, else to ``pkg`` (whose ``__init__`` defines ``name``). Each strongly
   connected component of the module graph is shown with one cycle through it and the import lines
   (file:line) that close it;
2. cycles between the top-level packages (an edge ``plant_model -> fmu_src`` for each module of
   ``plant_model`` importing one of ``fmu_src``), and imports against the declared direction
   ``cosim -> plant_model -> fmu_src`` (``LAYERS``);
3. modules over ``--limit`` lines (600), Python and C, with the first line of their docstring (or
   leading comment), where a module that large says why it is one concern.

Exit status 1 when there is a cycle (between modules or between packages) or an import against the
declared direction, else 0. Not a test in itself: ``tests/test_architecture.py`` asserts the same.

    .venv/bin/python benchmarks/architecture.py [--root DIR] [--limit 600]
"""
from __future__ import annotations

import argparse
import ast
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fmu_src", "plant_model", "cosim")
# The declared direction between the top-level packages: each may import those after it only.
LAYERS = ("cosim", "plant_model", "fmu_src")
LIMIT = 600


@dataclass(frozen=True)
class Edge:
    """One import statement of module ``source`` naming project module ``target``."""

    source: str
    target: str
    path: str        # file of the statement, relative to the root
    line: int
    kind: str        # "module" (module level), "lazy" (inside a function) or "typing"

    def where(self) -> str:
        return f"{self.path}:{self.line} ({self.kind})"


def module_files(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """``{dotted module name: file}`` of every Python module under the packages."""
    out = {}
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.AST):
    """``(node, kind)`` for each import statement of ``tree``, with where it sits."""
    def visit(node, kind):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, kind
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                yield from visit(child, "lazy" if kind == "module" else kind)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for stmt in child.body:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), "typing")
                for stmt in child.orelse:
                    yield from visit(ast.Module(body=[stmt], type_ignores=[]), kind)
            else:
                yield from visit(child, kind)
    yield from visit(tree, "module")


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute name of ``from <node.module> import ...`` written in ``module``."""
    if not node.level:
        return node.module or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    if node.level - 1 > len(package):
        raise ValueError(f"{module}: relative import beyond the top-level package")
    base = package[:len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _project_target(name: str, modules) -> str | None:
    """The project module that importing ``name`` executes last (the longest known prefix)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def import_edges(root: Path, packages=PACKAGES) -> tuple[dict[str, Path], list[Edge]]:
    """The project's modules and every import between two of them."""
    modules = module_files(root, packages)
    edges = []
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        rel = path.relative_to(root).as_posix()
        is_package = path.name == "__init__.py"
        for node, kind in _imports(tree):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                base = _resolve(module, is_package, node)
                targets = []
                for alias in node.names:
                    full = f"{base}.{alias.name}" if base else alias.name
                    targets.append(full if full in modules else base)
            for name in targets:
                target = _project_target(name, modules)
                if target is not None and target != module:
                    edges.append(Edge(module, target, rel, node.lineno, kind))
    return modules, list(dict.fromkeys(edges))     # one edge per statement and target


def strongly_connected(nodes, successors) -> list[list[str]]:
    """Components of more than one node of the graph (Tarjan's algorithm, iterative)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for start in sorted(nodes):
        if start in index:
            continue
        work = [(start, iter(sorted(successors.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            for child in children:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(successors.get(child, ())))))
                    break
                if child in on_stack:
                    low[node] = min(low[node], index[child])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        out.append(sorted(component))
    return sorted(out)


def one_cycle(component: list[str], successors) -> list[str]:
    """A shortest cycle through the component's first node (breadth-first), closed: [a, ..., a]."""
    members, start = set(component), component[0]
    previous = {start: None}
    queue = [start]
    while queue:
        node = queue.pop(0)
        for child in sorted(successors.get(node, ())):
            if child == start:
                path = [node]
                while previous[path[-1]] is not None:
                    path.append(previous[path[-1]])
                return path[::-1] + [start]
            if child in members and child not in previous:
                previous[child] = node
                queue.append(child)
    raise AssertionError(f"no cycle through {start}")  # a component always has one


def _graph(edges, key=lambda name: name):
    successors: dict[str, set[str]] = {}
    by_pair: dict[tuple[str, str], list[Edge]] = {}
    for e in edges:
        a, b = key(e.source), key(e.target)
        if a == b:
            continue
        successors.setdefault(a, set()).add(b)
        by_pair.setdefault((a, b), []).append(e)
    return successors, by_pair


def module_cycles(edges) -> list[tuple[list[str], list[list[Edge]]]]:
    """Each cycle among modules: (cycle [a, b, ..., a], the import statements of each hop)."""
    successors, by_pair = _graph(edges)
    nodes = set(successors) | {b for bs in successors.values() for b in bs}
    out = []
    for component in strongly_connected(nodes, successors):
        cycle = one_cycle(component, successors)
        out.append((cycle, [by_pair[(a, b)] for a, b in zip(cycle, cycle[1:])]))
    return out


def top_package(module: str) -> str:
    return module.split(".")[0]


def package_cycles(edges):
    """Cycles between the top-level packages, like :func:`module_cycles`."""
    successors, by_pair = _graph(edges, top_package)
    nodes = set(successors) | {b for bs in successors.values() for b in bs}
    return [(cycle, [by_pair[(a, b)] for a, b in zip(cycle, cycle[1:])])
            for cycle in map(lambda c: one_cycle(c, successors),
                             strongly_connected(nodes, successors))]


def against_layers(edges, layers=LAYERS) -> list[Edge]:
    """Imports from a package to one declared above it (``layers`` lists them top first)."""
    rank = {name: i for i, name in enumerate(layers)}
    return [e for e in edges
            if top_package(e.source) in rank and top_package(e.target) in rank
            and rank[top_package(e.target)] < rank[top_package(e.source)]]


def _first_line(path: Path) -> str:
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix == ".py":
        try:
            doc = ast.get_docstring(ast.parse(text)) or ""
        except SyntaxError:
            doc = ""
        return (doc.strip().splitlines() or [""])[0].strip()
    for line in text.lstrip().splitlines():    # C: the first line of text of the leading comment
        line = line.strip().removeprefix("/*").removeprefix("//").removesuffix("*/").strip(" *")
        if line:
            return line
    return ""


def long_modules(root: Path, packages=PACKAGES, limit: int = LIMIT) -> list[tuple[str, int, str]]:
    """``(path, lines, first docstring line)`` of the Python and C modules over ``limit`` lines."""
    out = []
    for package in packages:
        for path in sorted((root / package).rglob("*")):
            if path.suffix not in (".py", ".c", ".h") or "__pycache__" in path.parts:
                continue
            lines = len(path.read_text(encoding="utf-8", errors="replace").splitlines())
            if lines > limit:
                out.append((path.relative_to(root).as_posix(), lines, _first_line(path)))
    return sorted(out, key=lambda item: -item[1])


def _hops(cycle, hops) -> list[str]:
    out = []
    for (a, b), statements in zip(zip(cycle, cycle[1:]), hops):
        where = ", ".join(e.where() for e in statements[:3])
        more = f" (+{len(statements) - 3} more)" if len(statements) > 3 else ""
        out.append(f"      {a} -> {b}: {where}{more}")
    return out


def report(root: Path = ROOT, limit: int = LIMIT, packages=PACKAGES) -> tuple[str, int]:
    """The printed report and the exit status."""
    modules, edges = import_edges(root, packages)
    cycles, pkg_cycles, against = module_cycles(edges), package_cycles(edges), against_layers(edges)
    large = long_modules(root, packages, limit)
    lazy = sum(e.kind == "lazy" for e in edges)
    lines = [f"architecture of {root}: {len(modules)} modules in {', '.join(packages)}, "
             f"{len(edges)} imports between them ({lazy} inside functions)", "",
             f"import cycles among modules: {len(cycles)}"]
    for cycle, hops in cycles:
        lines.append("  " + " -> ".join(cycle))
        lines += _hops(cycle, hops)
    lines += ["", f"import cycles between packages: {len(pkg_cycles)}"]
    for cycle, hops in pkg_cycles:
        lines.append("  " + " -> ".join(cycle))
        lines += _hops(cycle, hops)
    lines += ["", f"imports against the direction {' -> '.join(LAYERS)}: {len(against)}"]
    lines += [f"  {e.source} -> {e.target}: {e.where()}" for e in against]
    py = sum(p.endswith(".py") for p, _, _ in large)
    lines += ["", f"modules over {limit} lines: {len(large)} ({py} Python, {len(large) - py} C)"]
    lines += [f"  {lines_:5d}  {path}  -- {doc[:90]}" for path, lines_, doc in large]
    status = 1 if cycles or pkg_cycles or against else 0
    lines += ["", "status: " + ("FAIL (cycles or imports against the direction)" if status
                                else "ok (no cycle)")]
    return "\n".join(lines), status


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="project root (default: this one)")
    parser.add_argument("--limit", type=int, default=LIMIT, help="lines over which a module is "
                        "listed (default: %(default)s)")
    args = parser.parse_args(argv)
    text, status = report(args.root.resolve(), args.limit)
    print(text)
    return status


if __name__ == "__main__":
    sys.exit(main())
