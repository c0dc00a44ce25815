"""The import structure (benchmarks/architecture.py): the checker itself on small made-up trees, then
the project: no import cycle among its modules (lazy imports included) nor between its packages, and
imports in the declared direction ``cosim -> plant_model -> fmu_src`` only."""
from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_checker():
    spec = importlib.util.spec_from_file_location("nfbc_architecture",
                                                  ROOT / "benchmarks" / "architecture.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


arch = _load_checker()


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text), encoding="utf-8")
    for package in arch.PACKAGES:
        (root / package).mkdir(exist_ok=True)
        (root / package / "__init__.py").touch()
    return root


ACYCLIC = {
    "fmu_src/core/__init__.py": "",
    "fmu_src/core/rk.py": "import math\n",
    "fmu_src/core/stack.py": "from .rk import step\nfrom . import rk\n",
    "plant_model/arm.py": "from fmu_src.core import rk\n",
    "cosim/engine/__init__.py": "from .base import Engine\n",
    "cosim/engine/base.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                            "    from plant_model import arm\n",
    "cosim/cli.py": "def main():\n    from .engine import base\n    import plant_model.arm\n",
}


def test_an_acyclic_tree_in_the_declared_direction_passes(tmp_path):
    root = _tree(tmp_path, ACYCLIC)
    modules, edges = arch.import_edges(root)
    assert "fmu_src.core.rk" in modules and "cosim.engine" in modules
    pairs = {(e.source, e.target, e.kind) for e in edges}
    assert ("fmu_src.core.stack", "fmu_src.core.rk", "module") in pairs   # relative, both forms
    assert ("cosim.engine", "cosim.engine.base", "module") in pairs       # from a package's init
    assert ("cosim.engine.base", "plant_model.arm", "typing") in pairs
    assert ("cosim.cli", "cosim.engine.base", "lazy") in pairs
    assert ("cosim.cli", "plant_model.arm", "lazy") in pairs
    assert not any(e.target == "math" for e in edges)                     # third-party: no edge
    text, status = arch.report(root)
    assert status == 0, text
    assert "import cycles among modules: 0" in text


def test_a_lazy_relative_cycle_and_a_package_cycle_are_found(tmp_path):
    root = _tree(tmp_path, {
        **ACYCLIC,
        # rk imports stack back inside a function: a module cycle through a lazy import
        "fmu_src/core/rk.py": "def step():\n    from . import stack\n",
        # fmu_src imports plant_model, which imports fmu_src: a cycle between packages only
        "fmu_src/exact.py": "from plant_model.arm import f\n",
    })
    _, edges = arch.import_edges(root)
    cycles = arch.module_cycles(edges)
    assert [c for c, _ in cycles] == [["fmu_src.core.rk", "fmu_src.core.stack", "fmu_src.core.rk"]]
    (back, *_), = [h for h in cycles[0][1] if h[0].source == "fmu_src.core.rk"]
    assert (back.kind, back.path, back.line) == ("lazy", "fmu_src/core/rk.py", 2)
    assert [c for c, _ in arch.package_cycles(edges)] == [["fmu_src", "plant_model", "fmu_src"]]
    assert [(e.source, e.target) for e in arch.against_layers(edges)] == \
        [("fmu_src.exact", "plant_model.arm")]
    text, status = arch.report(root)
    assert status == 1
    assert "fmu_src.core.rk -> fmu_src.core.stack -> fmu_src.core.rk" in text
    assert "fmu_src/core/rk.py:2 (lazy)" in text


def test_a_three_module_cycle_is_shown_once_with_each_hop(tmp_path):
    root = _tree(tmp_path, {"cosim/a.py": "from . import b\n", "cosim/b.py": "from .c import x\n",
                            "cosim/c.py": "def f():\n    import cosim.a\n"})
    _, edges = arch.import_edges(root)
    (cycle, hops), = arch.module_cycles(edges)
    assert cycle == ["cosim.a", "cosim.b", "cosim.c", "cosim.a"]
    assert [(h[0].source, h[0].target) for h in hops] == \
        [("cosim.a", "cosim.b"), ("cosim.b", "cosim.c"), ("cosim.c", "cosim.a")]


def test_long_python_and_c_modules_are_listed_with_their_first_doc_line(tmp_path):
    root = _tree(tmp_path, {
        "cosim/big.py": '"""One concern: why it is long."""\n' + "x = 1\n" * 20,
        "cosim/small.py": "x = 1\n",
        "fmu_src/big.c": "/* The C part. */\n" + "int x;\n" * 30,
    })
    assert arch.long_modules(root, limit=20) == [
        ("fmu_src/big.c", 31, "The C part."), ("cosim/big.py", 21, "One concern: why it is long.")]


@pytest.fixture(scope="module")
def project_edges():
    """``arch.import_edges(ROOT)``, read once for the tests of the project's own tree (each test
    only reads it)."""
    return arch.import_edges(ROOT)


def test_the_project_has_no_import_cycle_and_imports_one_way(project_edges):
    modules, edges = project_edges
    assert len(modules) > 30                       # the checker reads the real packages
    assert arch.module_cycles(edges) == []
    assert arch.package_cycles(edges) == []
    assert arch.against_layers(edges) == []


# Inside the packages: (importing modules, imported modules it must not reach, why)
INNER_LAYERS = [
    ("fmu_src.core", ("fmu_src.fmi", "fmu_src.controller_fmu", "fmu_src.pid_fmu"),
     "the numerical core knows nothing of FMI"),
    ("fmu_src.fmi", ("fmu_src.core",), "the FMI layer serves any slave, not the controller"),
    ("cosim.scenarios", ("cosim.engine", "cosim.study", "cosim.cli", "cosim.compare"),
     "scenarios are read before anything runs them"),
    ("cosim.engine", ("cosim.study", "cosim.cli", "cosim.compare"), "the engine runs one plan"),
    ("cosim.study", ("cosim.cli", "cosim.compare"), "studies are below the tools"),
]


@pytest.mark.parametrize("source,forbidden,why", INNER_LAYERS, ids=[r[0] for r in INNER_LAYERS])
def test_the_inner_layers_point_one_way(project_edges, source, forbidden, why):
    _, edges = project_edges
    mine = [e for e in edges if e.source == source or e.source.startswith(source + ".")]
    assert mine, f"no import read from {source}: the rule checks nothing"
    back = [f"{e.path}:{e.line} {e.source} -> {e.target}" for e in mine
            if any(e.target == f or e.target.startswith(f + ".") for f in forbidden)]
    assert back == [], f"{why}: {back}"


def test_an_inner_rule_catches_a_lazy_import_against_it(tmp_path):
    root = _tree(tmp_path, {
        "cosim/__init__.py": "",
        "cosim/scenarios/__init__.py": "",
        "cosim/scenarios/schema.py": "def f():\n    from ..engine import run\n",
        "cosim/engine/__init__.py": "",
        "cosim/engine/run.py": "from ..scenarios import schema\n",
    })
    _, edges = arch.import_edges(root)
    back = [e for e in edges if e.source.startswith("cosim.scenarios")
            and e.target.startswith("cosim.engine")]
    assert [(e.source, e.kind) for e in back] == [("cosim.scenarios.schema", "lazy")]
    assert arch.module_cycles(edges)               # and the two modules form a cycle
