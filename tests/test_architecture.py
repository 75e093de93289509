"""The package's shape (issue 17; docs/architecture.md §Layers): no import circle among dbsope's modules, every
module importing only from its layer or below (``LAYERS``), no module over ``MAX_LINES`` lines, and the
infrastructure (``dbsope.parallel`` and everything it imports) nothing from the agents, environments, estimators or
experiments.

The import graph is static (``ast``) and holds every import a module can execute: module level and inside functions,
``import a.b`` and ``from a import b``, absolute and relative; only imports under ``if TYPE_CHECKING:`` are left out
(they never run). An edge points at the module named: ``from dbsope.envs.core import X`` is an edge to
``dbsope.envs.core``, ``from dbsope import cache`` one to ``dbsope.cache``, ``from dbsope.envs import X`` (X not a
submodule) one to the package ``dbsope.envs`` itself. The parent packages Python initialises on the way
(``dbsope.envs``'s ``__init__`` before ``dbsope.envs.core``) are not edges: every submodule would otherwise be in a
circle with its own package, which imports it.

Package ``__init__`` nodes are excluded from the circle check among modules: an edge to a package is replaced by
what importing the package runs (its ``__init__``'s module-level imports; a lazy import inside a package function,
such as ``dbsope.__getattr__``, runs only when that attribute is used and is not followed), so a circle through a
package's re-exports is still found between the modules it re-exports. A second check covers the ``__init__``
nodes themselves: no module imports a package (its own or an enclosing one) whose ``__init__`` imports that module
back.

Offenders that other branches fix are listed in ``PENDING_UNTIL_MERGE``; an entry that no longer offends fails the
test, so the list is emptied as those branches are merged.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

from dbsope import paths

PACKAGE = paths.repo_root() / "dbsope"
MAX_LINES = 450
UPPER_LAYERS: tuple[str, ...] = ("dbsope.agents", "dbsope.envs", "dbsope.ope", "dbsope.experiments")
INFRASTRUCTURE: tuple[str, ...] = ("dbsope.parallel",)
"""Packages that must not reach ``UPPER_LAYERS``, not even through the modules they import."""

LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "paths",
        "io",
        "config",
        "versions",
        "policy",
        "data",
        "cache_checks",
        "cache",
        "cache_artifact",
        "cache_manifest",
        "plotting",
        "verdicts",
    ),
    ("bgm", "parallel", "notebooks"),
    ("envs", "ope"),
    ("agents", "problems"),
    ("experiments",),
    ("evaluation", "cli"),
)
"""The package's layers, lowest first (docs/architecture.md): a module imports only from its own layer or below.
Foundation (paths, files, configs, versions, data schema, cache, plotting); the simulator and the infrastructure
(executors, notebook runner); the MDPs and the estimators; the controllers; the experiment pipelines; the front
ends (``dbsope evaluate`` and the command line)."""

PENDING_UNTIL_MERGE: dict[str, str] = {}
"""Offender → the branch that removes it. The lead deletes each entry when that branch is merged."""


# ---------------------------------------------------------------------------------------------------- the graph
def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, Path]:
    """Every module of the package: dotted name → file (a package's name → its ``__init__.py``)."""
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def is_package(name: str) -> bool:
    return modules()[name].name == "__init__.py"


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _import_nodes(tree: ast.AST, in_functions: bool) -> Iterator[ast.Import | ast.ImportFrom]:
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                yield from _import_nodes(ast.Module(body=[child], type_ignores=[]), in_functions)
            continue
        if not in_functions and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        yield from _import_nodes(node, in_functions)


def _known(name: str) -> str | None:
    """The longest prefix of ``name`` that is a module of the package (``dbsope.x.Y`` → ``dbsope.x``)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules():
            return candidate
    return None


def imports_of(name: str) -> set[str]:
    """The package modules that module ``name`` imports (see the module docstring for what counts); of a package's
    ``__init__`` only the imports that importing the package runs (not those inside its functions)."""
    path = modules()[name]
    package = name if is_package(name) else name.rpartition(".")[0]
    out: set[str] = set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path)), in_functions=not is_package(name)):
        if isinstance(node, ast.Import):
            targets = [_known(alias.name) for alias in node.names]
        else:
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            targets = [_known(f"{base}.{alias.name}") or _known(base) for alias in node.names]
        out.update(t for t in targets if t is not None and t != name)
    return out


@cache
def graph() -> dict[str, frozenset[str]]:
    """Module → the modules it imports, packages included."""
    return {name: frozenset(imports_of(name)) for name in modules()}


def _through_packages(name: str) -> set[str]:
    """What importing ``name`` reaches without passing a plain module: a package is replaced by its imports."""
    out: set[str] = set()
    seen: set[str] = set()
    todo = list(graph()[name])
    while todo:
        target = todo.pop()
        if target in seen:
            continue
        seen.add(target)
        if is_package(target):
            todo.extend(graph()[target])
        else:
            out.add(target)
    return out


def module_graph() -> dict[str, set[str]]:
    """The graph among plain modules, every package ``__init__`` replaced by what it imports."""
    return {name: _through_packages(name) for name in modules() if not is_package(name)}


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted; every import circle
    lies inside one of them."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10 * len(edges) + 100))
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def reachable(start: str, edges: dict[str, frozenset[str]]) -> set[str]:
    seen: set[str] = set()
    todo = [start]
    while todo:
        for w in edges.get(todo.pop(), ()):
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return seen


def _check_pending(kind: str, offenders: set[str]) -> None:
    pending = {k for k in PENDING_UNTIL_MERGE if k.startswith(f"{kind}: ")}
    new = sorted(offenders - pending)
    fixed = sorted(pending - offenders)
    assert not new, f"new {kind} offenders: {new}"
    assert not fixed, f"fixed, remove from PENDING_UNTIL_MERGE: {fixed}"


# ---------------------------------------------------------------------------------------------------- the checks
def test_no_import_circle_among_modules() -> None:
    found = {"circle: " + " <-> ".join(c) for c in circles(module_graph())}
    _check_pending("circle", found)


def test_no_module_imports_a_package_that_imports_it_back() -> None:
    g = graph()
    offenders = []
    for name in modules():
        for target in g[name]:
            if is_package(target) and name.startswith(f"{target}.") and name in reachable(target, g):
                offenders.append(f"{name} imports {target}, whose __init__ imports it back")
    assert not offenders, offenders


def test_no_module_over_the_size_limit() -> None:
    sizes = {p: len(p.read_text().splitlines()) for p in modules().values()}
    found = {f"size: {p.relative_to(PACKAGE.parent).as_posix()}" for p, n in sizes.items() if n > MAX_LINES}
    _check_pending("size", found)


def layer_of(name: str) -> int:
    top = name.split(".")[1] if "." in name else ""
    for i, members in enumerate(LAYERS):
        if top in members:
            return i
    raise KeyError(top)


def test_every_module_imports_only_from_its_layer_or_below() -> None:
    tops = {m.split(".")[1] for m in modules() if "." in m}
    assigned = {t for members in LAYERS for t in members}
    assert tops <= assigned, f"give {sorted(tops - assigned)} a place in LAYERS"
    assert assigned <= tops, f"LAYERS names modules that do not exist: {sorted(assigned - tops)}"
    upward = [
        f"{m} (layer {layer_of(m)}) imports {t} (layer {layer_of(t)})"
        for m, targets in module_graph().items()
        if "." in m
        for t in sorted(targets)
        if layer_of(t) > layer_of(m)
    ]
    assert not upward, upward


@pytest.mark.parametrize("package", INFRASTRUCTURE)
def test_infrastructure_reaches_no_upper_layer(package: str) -> None:
    """Statically (every module of the package, through everything it imports, function-level imports included)
    and on a fresh import in a subprocess."""
    g = graph()
    own = [m for m in modules() if m == package or m.startswith(f"{package}.")]
    assert len(own) > 1, f"{package}: expected a package of several modules, found {own}"
    for m in own:
        upper = sorted(t for t in reachable(m, g) if t.startswith(UPPER_LAYERS))
        assert not upper, f"{m} reaches {upper}"
    code = f"import sys, {package}; print(sorted(m for m in sys.modules if m.startswith({UPPER_LAYERS!r})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.strip() == "[]", out.stdout


# ---------------------------------------------------------------------------------------------------- the checker
def test_the_checks_find_what_they_look_for() -> None:
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []
    g = graph()
    assert "dbsope.cache" in g["dbsope.parallel.cached"]
    assert "dbsope.parallel.executor" in g["dbsope.parallel"]
    assert "dbsope.experiments.ope_benchmark" in g["dbsope.experiments.ope_diagnosis"]  # a package: kept here
    assert "dbsope.experiments.ope_benchmark.config" in module_graph()["dbsope.experiments.ope_diagnosis"]
    assert "dbsope.experiments.ope_benchmark" not in module_graph()["dbsope.experiments.ope_diagnosis"]
    lazy = "dbsope.evaluation.core"  # imports ope_benchmark inside a function only
    assert "dbsope.experiments.ope_benchmark" in g[lazy]


def test_the_checks_fail_on_planted_offenders(monkeypatch: pytest.MonkeyPatch) -> None:
    """A submodule importing its own package, and an infrastructure module importing a controller, are caught."""
    real = imports_of
    planted = {"dbsope.envs.open_loop": "dbsope.envs", "dbsope.parallel.cached": "dbsope.agents.training"}
    monkeypatch.setattr(sys.modules[__name__], "imports_of", lambda n: real(n) | {planted.get(n, n)} - {n})
    graph.cache_clear()
    try:
        with pytest.raises(AssertionError, match="dbsope.envs.open_loop imports dbsope.envs"):
            test_no_module_imports_a_package_that_imports_it_back()
        with pytest.raises(AssertionError, match=r"dbsope.parallel(.cached)? reaches \[.*dbsope.agents.training"):
            test_infrastructure_reaches_no_upper_layer("dbsope.parallel")
        with pytest.raises(AssertionError, match="dbsope.parallel.cached .layer 1. imports dbsope.agents.training"):
            test_every_module_imports_only_from_its_layer_or_below()
    finally:
        graph.cache_clear()
