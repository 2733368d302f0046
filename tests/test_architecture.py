"""The shape of the code's imports (issue 17): no module cycle, no private name taken from another
module, and the import-linter contracts of pyproject.toml (``lint-imports``, which CI runs too).

The graph is grimp's (the library import-linter is built on), read from the source files, so these
tests import none of the packages they check.
"""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("annotate", "planner", "store", "prompts", "schemas")


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    sys.path.insert(0, str(REPO))  # grimp finds the packages of this checkout, not an installed copy
    try:
        return grimp.build_graph(*PACKAGES, cache_dir=None)
    finally:
        sys.path.remove(str(REPO))


def strongly_connected(graph: grimp.ImportGraph) -> list[list[str]]:
    """Every set of modules that import each other round a circle (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph.modules):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.find_modules_directly_imported_by(child)))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    component.append(m)
                    if m == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_module_imports_itself_round_a_circle(graph):
    cycles = strongly_connected(graph)
    described = []
    for component in cycles:
        a, b = component[0], component[1]
        there = graph.find_shortest_chain(importer=a, imported=b) or ()
        back = graph.find_shortest_chain(importer=b, imported=a) or ()
        described.append(f"{' -> '.join(there)} -> ... -> {' -> '.join(back[1:])} (modules {', '.join(component)})")
    assert not cycles, "import cycles:\n" + "\n".join(described)


def test_the_cycle_finder_finds_a_cycle():
    """The check above is only as good as its finder: a two-module circle and a three-module one."""

    class Fake:
        edges = {"a": {"b"}, "b": {"a", "c"}, "c": {"d"}, "d": {"e"}, "e": {"c"}, "f": {"a"}}
        modules = set(edges)

        def find_modules_directly_imported_by(self, m):
            return self.edges[m]

    assert sorted(strongly_connected(Fake())) == [["a", "b"], ["c", "d", "e"]]


def _module_of(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    """The module an ``from ... import`` names, relative imports resolved."""
    if not node.level:
        return node.module or ""
    base = module.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports(files: list[tuple[Path, str]], modules: set[str]) -> list[str]:
    """``from x import _name`` and ``x._name`` (``x`` one of our modules) where ``x`` is not the module
    itself; ``files`` are (path, module name) pairs."""
    found = []
    for path, module in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        aliases: dict[str, str] = {}  # local name -> our module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                source = _absolute(module, node, path.name == "__init__.py")
                if source.split(".")[0] not in PACKAGES:
                    continue
                for a in node.names:
                    if f"{source}.{a.name}" in modules:
                        aliases[a.asname or a.name] = f"{source}.{a.name}"
                    elif _private(a.name) and source != module:
                        found.append(f"{path.name}:{node.lineno} ({module}): from {source} import {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] in PACKAGES and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name)
                    and aliases.get(node.value.id, module) != module):
                found.append(f"{path.name}:{node.lineno} ({module}): {aliases[node.value.id]}.{node.attr}")
    return found


def _package_files() -> list[tuple[Path, str]]:
    return [(p, _module_of(p)) for pkg in PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))]


def test_no_module_takes_a_private_name_of_another(graph):
    found = private_imports(_package_files(), set(graph.modules))
    assert not found, "private names imported across modules (make them public, or move them):\n" + "\n".join(found)


def test_the_private_name_check_sees_every_form(tmp_path, graph):
    """A ``from store.x import _y`` and an ``alias._y`` on one of our modules are both caught; the
    module's own private names and dunders are not."""
    probe = tmp_path / "probe.py"
    probe.write_text("from store.reader import _SetArrays\nfrom annotate import reference as ref\n"
                     "from annotate.reference import __doc__\nfrom . import _sibling_is_another_module\n"
                     "ref._hidden(1)\n_mine = 1\nprint(_mine)\n")
    found = private_imports([(probe, "annotate.probe")], set(graph.modules))
    assert [f.split(": ", 1)[1] for f in found] == ["from store.reader import _SetArrays", "from annotate import _sibling_is_another_module",
                                                   "annotate.reference._hidden"]


def test_import_linter_contracts_are_kept():
    """``lint-imports`` with the contracts of pyproject.toml (layers between and inside the packages)."""
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.skip("lint-imports is not installed next to this Python (the dev extra has import-linter)")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([str(exe), "--no-cache"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "0 broken" in proc.stdout
