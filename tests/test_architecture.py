"""The tree's own rules, read from the source with ``ast`` (so a later change that breaks one fails here):

* no import cycle among the modules of service/ and worker/, counting imports inside functions;
* no private name (``_x``) imported from another module;
* a method's name is a string literal in at most 3 modules (its facts live in its registered object);
* bench/ and tests/ do not import each other (shared helpers live in :mod:`worker.testing` and
  :mod:`service.testing`);
* the numerics never import the web framework.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

from worker.engine.methods import REGISTRY

ROOT = Path(__file__).resolve().parents[1]


def _modules(*packages: str) -> dict[str, tuple[Path, bool]]:
    """Dotted module name -> (file, is a package's ``__init__``)."""
    out = {}
    for pkg in packages:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imports(module: str, is_pkg: bool, tree: ast.AST) -> list[tuple[str, str | None]]:
    """Every import in ``tree`` (at any depth) as (module imported from, name or None)."""
    out: list[tuple[str, str | None]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((alias.name, None) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            out.extend((source, alias.name) for alias in node.names)
    return out


MODULES = _modules("service", "worker")
TREES = {name: ast.parse(path.read_text()) for name, (path, _) in MODULES.items()}


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for name, (_, is_pkg) in MODULES.items():
        for source, imported in _imports(name, is_pkg, TREES[name]):
            target = f"{source}.{imported}" if imported and f"{source}.{imported}" in MODULES else source
            if target in MODULES and target != name:
                graph[name].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(MODULES):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        top = stack.pop()
                        on_stack.discard(top)
                        component.append(top)
                        if top == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


@pytest.mark.slow
def test_no_import_cycle_even_through_imports_inside_functions() -> None:
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph: dict[str, set[str]] = defaultdict(set, {"service.app": {"service.compute"},
                                                   "service.compute": {"service.app"}})
    assert _cycles(graph) == [["service.app", "service.compute"]]


@pytest.mark.slow
def test_no_private_name_is_imported_from_another_module() -> None:
    private = [(name, source, imported) for name, (_, is_pkg) in MODULES.items()
               for source, imported in _imports(name, is_pkg, TREES[name])
               if imported and imported.startswith("_") and not imported.startswith("__")]
    assert private == []


@pytest.mark.slow
@pytest.mark.parametrize("method", list(REGISTRY))
def test_a_method_name_is_a_literal_in_at_most_three_modules(method: str) -> None:
    where = sorted(name for name, tree in TREES.items()
                   if any(isinstance(node, ast.Constant) and node.value == method for node in ast.walk(tree)))
    assert f"worker.engine.methods.{method}" in where
    assert len(where) <= 3, where


@pytest.mark.slow
def test_bench_and_tests_do_not_import_each_other() -> None:
    for here, other in (("tests", "bench"), ("bench", "tests")):
        for name, (path, is_pkg) in _modules(here).items():
            imports = _imports(name, is_pkg, ast.parse(path.read_text()))
            bad = [s for s, _ in imports if s == other or s.startswith(f"{other}.")]
            assert bad == [], (name, bad)


def test_the_numerics_never_import_the_web_framework() -> None:
    web = ("fastapi", "starlette", "uvicorn", "pydantic", "service")
    for name, (_, is_pkg) in MODULES.items():
        if name.startswith("worker"):
            bad = [s for s, _ in _imports(name, is_pkg, TREES[name]) if s.split(".")[0] in web]
            assert bad == [], (name, bad)
