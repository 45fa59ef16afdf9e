"""The package's import graph reads one way down (issue 19): no import cycles, among modules or
among the package's folders, and no import of a module from a higher layer.

Every import statement of hocp/ counts, those inside functions (lazy imports) and under
``TYPE_CHECKING`` included: a lazy import is still a dependency."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "hocp"

#: the layers, bottom first, as README.md's layout lists them; a module imports only from its
#: own layer or below. A folder (hocp/lowlevel/ ...) is one unit; the package's __init__ too.
LAYERS = (
    ("foundation", {"hocp", "hocp.errors", "hocp.status", "hocp._interrupt", "hocp._fast", "hocp._codegen",
                    "hocp.progress", "hocp.outdir", "hocp.parallel", "hocp._dask_plugin"}),
    ("declaration", {"hocp.model", "hocp.noise", "hocp.derive", "hocp.lqr", "hocp.plants"}),
    ("between the levels", {"hocp.interface", "hocp.simulate", "hocp.analysis"}),
    ("low level", {"hocp.lowlevel", "hocp.controllers"}),
    ("high level and optimum", {"hocp.highlevel", "hocp.optimal", "hocp.baselines", "hocp.persist"}),
    ("figures", {"hocp.plotting", "hocp.run_plots"}),
    ("specs and studies", {"hocp.studies", "hocp.spec"}),
    ("runs", {"hocp.results", "hocp.optimum_runs", "hocp.runner", "hocp.verdicts", "hocp.sweep"}),
    ("command", {"hocp.cli", "hocp.__main__"}),
)


def _modules(root: Path = ROOT) -> dict[str, Path]:
    out = {}
    for f in root.rglob("*.py"):
        parts = f.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _targets(name: str, f: Path, node, mods: dict) -> list[str]:
    package = name if f.name == "__init__.py" else name.rsplit(".", 1)[0]
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in mods]
    base = node.module or ""
    if node.level:
        parts = package.split(".")
        base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
    out = []
    for a in node.names:
        if f"{base}.{a.name}" in mods:
            out.append(f"{base}.{a.name}")
        elif base in mods:
            out.append(base)
    return out


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """{module: the hocp modules it imports}, every import statement counted."""
    mods = _modules(root)
    graph = {}
    for name, f in mods.items():
        deps = set()
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps.update(t for t in _targets(name, f, node, mods) if t != name)
        graph[name] = deps
    return graph


def unit(name: str) -> str:
    """The layer unit of a module: its folder (hocp.lowlevel.controller -> hocp.lowlevel)."""
    parts = name.split(".")
    return ".".join(parts[:2])


def folded(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for m, deps in graph.items():
        out.setdefault(unit(m), set()).update(unit(d) for d in deps if unit(d) != unit(m))
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                found.append(sorted(comp))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def test_the_checker_finds_a_cycle_and_an_upward_import(tmp_path):
    """The checks can fail: a two-module cycle through a lazy import is found, folded too."""
    pkg = tmp_path / "hocp"
    (pkg / "lowlevel").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "lowlevel" / "__init__.py").write_text("")
    (pkg / "lowlevel" / "a.py").write_text("def f():\n    from ..highlevel import g\n")
    (pkg / "highlevel.py").write_text("from .lowlevel.a import f\n")
    g = import_graph(pkg)
    assert g["hocp.lowlevel.a"] == {"hocp.highlevel"} and g["hocp.highlevel"] == {"hocp.lowlevel.a"}
    assert cycles(g) == [["hocp.highlevel", "hocp.lowlevel.a"]]
    assert cycles(folded(g)) == [["hocp.highlevel", "hocp.lowlevel"]]


def test_no_import_cycles():
    g = import_graph()
    assert len(g) > 80
    assert cycles(g) == [], "modules that import each other, directly or not"
    assert cycles(folded(g)) == [], "folders that import each other, directly or not"


def test_every_module_has_a_layer():
    layer = {u: i for i, (_, units) in enumerate(LAYERS) for u in units}
    assert sorted(set(folded(import_graph())) - set(layer)) == []


@pytest.mark.parametrize("name", [n for n, _ in LAYERS])
def test_imports_point_down(name):
    layer = {u: i for i, (_, units) in enumerate(LAYERS) for u in units}
    here = dict(LAYERS)[name]
    up = sorted(f"{m} -> {d} ({LAYERS[layer[d]][0]})" for m, deps in folded(import_graph()).items()
                if m in here for d in deps if layer.get(d, -1) > layer[m])
    assert up == [], f"imports from a higher layer than {name!r}"


def test_every_controller_type_and_design_has_its_design_function():
    """The runner's dispatch table covers exactly what the loader accepts."""
    from hocp.runner import DESIGNS
    from hocp.spec.loader import CONTROLLER_TYPES, DESIGNS as HIER_DESIGNS
    want = {("hierarchical", d) for d in HIER_DESIGNS} | {(t, None) for t in CONTROLLER_TYPES if t != "hierarchical"}
    assert set(DESIGNS) == want and all(callable(f) for f in DESIGNS.values())


def test_the_tests_mirror_the_package():
    """Each test folder is named after a folder of hocp/ (its tests), and each folder of hocp/
    has one; the top-level modules' tests sit at the top."""
    tests = Path(__file__).resolve().parent
    test_dirs = {d.name for d in tests.iterdir() if d.is_dir() and d.name not in ("specs", "__pycache__")}
    packages = {d.name for d in ROOT.iterdir() if d.is_dir() and (d / "__init__.py").exists()}
    assert test_dirs - packages == set(), "test folders without a package folder of that name"
    assert packages - test_dirs == set(), "package folders without a test folder"
    assert all(f.name.startswith("test_") for d in test_dirs for f in (tests / d).glob("*.py"))


def test_a_test_imports_helpers_only_from_conftest_or_its_own_folder():
    """``from test_x import ...`` works only where test_x.py sits on sys.path: in the importing
    file's own folder (pytest puts it there), or conftest.py at the top. A helper imported from
    another folder's test file is found only when that file happened to be collected first (a
    subset run fails), so every such import names a file of the importer's own folder."""
    import ast
    tests = Path(__file__).resolve().parent
    bad = []
    for f in tests.rglob("test_*.py"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("test_"):
                if not (f.parent / f"{node.module}.py").exists():
                    bad.append(f"{f.relative_to(tests)}: from {node.module} import ...")
    assert not bad, bad

