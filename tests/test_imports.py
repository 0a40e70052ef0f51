"""The dependency direction of the package, read from the source (ast), lazy imports included.

- the method (``gdna_cli.model``) imports no data pipeline, rendering, file format, fitting,
  training, evaluation or application module;
- the bottom modules (errors, fileio, rotations, geometry, progress, the axis conventions) import
  nothing above them;
- no two modules import each other, directly or through others (no cycles).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "gdna_cli"
SRC = Path(__file__).resolve().parents[1] / "src" / PACKAGE

# What the method may not import (module-name prefixes).
FORBIDDEN_FOR_MODEL = ("data", "render", "formats", "fit", "train", "evaluate", "cli", "commands", "inference", "api",
                       "devmodels")
# Bottom modules and what they may import from the package.
BOTTOM = {
    "errors": (),
    "fileio": ("errors",),
    "rotations": ("errors",),
    "geometry": ("errors",),
    "progress": (),
    "formats.conventions": (),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in SRC.rglob("*.py")}


def imported_modules(path: Path, known: set[str]) -> set[str]:
    """The package's modules this file imports anywhere (top level or inside functions), without the prefix."""
    own = module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join([*base, node.module] if node.module else base)
                mod = f"{PACKAGE}.{mod}" if mod else PACKAGE
            else:
                mod = node.module or ""
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for name in names:
            if name == PACKAGE or not name.startswith(PACKAGE + "."):
                continue
            rel = name[len(PACKAGE) + 1:]
            # the longest known module that the dotted name starts with (an attribute import names its module)
            while rel and rel not in known:
                rel = rel.rpartition(".")[0]
            if rel and rel != own:
                found.add(rel)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = all_modules()
    known = set(modules)
    return {name: imported_modules(path, known) for name, path in modules.items()}


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's components with more than one module (iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    out: list[list[str]] = []
    counter = 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in graph:
                    continue
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                comp = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    comp.append(member)
                    if member == node:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def is_under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_graph_is_read(graph):
    assert "model.fields" in graph and "model.deformer" in graph["model.fields"]
    assert "formats.avatar" in graph["formats.gltf"]


def test_the_method_imports_no_application_module(graph):
    bad = {m: sorted(d for d in deps if any(is_under(d, f) for f in FORBIDDEN_FOR_MODEL))
           for m, deps in graph.items() if is_under(m, "model")}
    assert {m: d for m, d in bad.items() if d} == {}


def test_bottom_modules_import_nothing_above_them(graph):
    bad = {m: sorted(set(graph[m]) - set(allowed)) for m, allowed in BOTTOM.items() if m in graph}
    assert {m: d for m, d in bad.items() if d} == {}


def test_no_import_cycles(graph):
    assert strongly_connected(graph) == []


def test_the_cycle_check_finds_a_cycle():
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []
