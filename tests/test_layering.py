"""The package's import graph, read from the source (AST, every import statement, also those
inside functions): no cycles between modules, no import up the layers, inference never
imports training, objects never import the collision stage."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "cellpose6d"
# Stages that run at inference: none of them may import cellpose6d.train.
INFERENCE = ("estimate", "refine", "segment", "verify", "collide", "pipeline")
# Layers, lowest first: a module may import its own package and lower layers only. The
# stages follow the data flow (segment/estimate -> refine/verify/collide -> pipeline); the
# profiler and training sit above the pipeline, the command-line apps on top.
LAYERS = [
    {"errors"},
    {"yamlio"},
    {"types", "registry", "weights", "config"},
    {"geometry", "cell", "render"},
    {"nn", "objects", "calibrate"},
    {"data"},
    {"segment", "estimate"},
    {"refine", "verify", "collide"},
    {"pipeline"},
    {"eval"},
    {"train"},
    {"apps", "cli"},
]


def _module_name(path: Path, pkg: Path) -> str:
    parts = list(path.relative_to(pkg.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _targets(mod: str, is_pkg: bool, node: ast.Import | ast.ImportFrom, modules: set[str]) -> list[str]:
    """The cellpose6d modules an import statement names (``from pkg import module`` names the
    module, ``from module import name`` the module)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = mod.split(".") if is_pkg else mod.split(".")[:-1]
            base = base[:len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        names = [f"{prefix}.{a.name}" if f"{prefix}.{a.name}" in modules else prefix for a in node.names]
    out = []
    for t in names:
        while t and t not in modules:   # a name inside a module -> that module
            t = t.rpartition(".")[0]
        if t and t != mod:
            out.append(t)
    return out


def import_graph(pkg: Path = PKG) -> dict[str, set[str]]:
    """{module: modules of the package it imports}, e.g. "cellpose6d.refine.learned" ->
    {"cellpose6d.weights", ...}."""
    files = {_module_name(p, pkg): p for p in sorted(pkg.rglob("*.py"))}
    modules = set(files)
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        deps: set[str] = set()
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                deps.update(_targets(mod, path.name == "__init__.py", node, modules))
        graph[mod] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_cycle_finder_on_a_hand_made_graph():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a", "e"}, "e": {"d"}, "f": set(), "g": {"g"}}
    assert sorted(cycles(g)) == [["a", "b", "c"], ["d", "e"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_import_resolution_on_a_hand_made_package(tmp_path):
    pkg = tmp_path / "cellpose6d"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "low.py").write_text("X = 1\n")
    (pkg / "sub" / "__init__.py").write_text("from .. import low\n")
    (pkg / "sub" / "a.py").write_text("from ..low import X\n\ndef f():\n    from . import b\n")
    (pkg / "sub" / "b.py").write_text("import cellpose6d.sub.a\n")
    g = import_graph(pkg)
    assert g["cellpose6d.sub"] == {"cellpose6d.low"}
    assert g["cellpose6d.sub.a"] == {"cellpose6d.low", "cellpose6d.sub.b"}
    assert cycles(g) == [["cellpose6d.sub.a", "cellpose6d.sub.b"]]


def test_no_import_cycles(graph):
    assert cycles(graph) == []


def _package(mod: str) -> str | None:
    """"cellpose6d.estimate.crops" -> "estimate"; None for the root package (the public
    facade: importing it for ``__version__`` is no layer dependency)."""
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else None


def test_no_import_goes_up_the_layers(graph):
    rank = {p: i for i, layer in enumerate(LAYERS) for p in layer}
    packages = {_package(m) for m in graph} - {None}
    assert packages <= set(rank), f"packages without a layer (add them to LAYERS): {sorted(packages - set(rank))}"
    up = sorted((m, d) for m, deps in graph.items() for d in deps
                if _package(m) and _package(d) and _package(m) != _package(d)
                and rank[_package(d)] > rank[_package(m)])
    assert up == []


@pytest.mark.parametrize("stage", INFERENCE)
def test_inference_does_not_import_training(graph, stage):
    prefix = f"cellpose6d.{stage}"
    bad = {m: sorted(d for d in deps if d == "cellpose6d.train" or d.startswith("cellpose6d.train."))
           for m, deps in graph.items() if m == prefix or m.startswith(prefix + ".")}
    assert {m: d for m, d in bad.items() if d} == {}


def test_objects_do_not_import_the_collision_stage(graph):
    bad = {m: sorted(d for d in deps if d.startswith("cellpose6d.collide"))
           for m, deps in graph.items() if m.startswith("cellpose6d.objects")}
    assert {m: d for m, d in bad.items() if d} == {}
