"""The package layers, read from the source with ``ast``: every import (module level and inside functions, under
``if TYPE_CHECKING`` too) of every ``.py`` file under ``quadrace/``, ``acmpc/``, ``hil/``, ``quadrace_cli/`` and
of ``cli.py``.

Layers, bottom to top: ``quadrace`` (the world) -> ``acmpc`` (learning) -> ``hil`` (flight) -> ``quadrace_cli``
(the CLI wiring) -> ``cli`` (the checkout's shim). A module may import its own layer and those below it, never one
above. Entry points (``quadrace/__main__.py``: ``python -m quadrace``) rank at the top wherever they sit, and no
module imports them. No import circle
among modules: importing ``a.b.c`` also runs the package ``a.b`` (its ``__init__``), so that counts as an import
of ``a.b`` too, except from inside ``a.b`` itself (a package's own modules run with it already set up).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("quadrace", "acmpc", "hil", "quadrace_cli", "cli")  # bottom to top
RANK = {name: i for i, name in enumerate(LAYERS)}
ENTRY_POINTS = ("quadrace.__main__",)  # run by Python (``-m``), imported by nothing: they may import the CLI


def module_files() -> dict[str, Path]:
    """Module name -> file, for every module of the layers (a package is its ``__init__.py``)."""
    files = {}
    for layer in LAYERS:
        folder = ROOT / layer
        paths = sorted(folder.rglob("*.py")) if folder.is_dir() else [ROOT / f"{layer}.py"]
        for path in paths:
            if not path.exists():
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            files[".".join(parts)] = path
    return files


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of a dotted ``name`` that is one of our modules (``None``: not ours)."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> list[tuple[int, str, str]]:
    """``(line, the import as written, the module it loads)`` for every import in the file that names one of ours."""
    package = module if is_package(path) else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = resolve(alias.name, modules)
                if target:
                    found.append((node.lineno, f"import {alias.name}", target))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            written = f"from {'.' * node.level}{node.module or ''} import {', '.join(a.name for a in node.names)}"
            for alias in node.names:  # `from a import b`: the module a.b where there is one, else a
                target = resolve(f"{origin}.{alias.name}", modules) or resolve(origin, modules)
                if target:
                    found.append((node.lineno, written, target))
    return sorted(found)


def import_graph() -> tuple[dict[str, set[str]], dict[tuple[str, str], tuple[int, str]]]:
    """Module -> modules it makes Python run, and where each edge is written (the first such line)."""
    modules = module_files()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    where: dict[tuple[str, str], tuple[int, str]] = {}
    for module, path in modules.items():
        for line, written, target in imports_of(module, path, modules):
            parts = target.split(".")
            loaded = [target] + [".".join(parts[:n]) for n in range(1, len(parts))]
            for dep in loaded:
                own_package = module == dep or module.startswith(dep + ".")
                if dep != target and own_package:
                    continue  # a parent package of the importer: already set up when the importer runs
                if dep == module:
                    continue
                graph[module].add(dep)
                where.setdefault((module, dep), (line, written))
    return graph, where


def layer(module: str) -> str:
    return LAYERS[-1] if module in ENTRY_POINTS else module.split(".")[0]


def test_no_module_imports_a_layer_above_its_own():
    modules = module_files()
    upward = []
    for module, path in modules.items():
        for line, written, target in imports_of(module, path, modules):
            if RANK[layer(target)] > RANK[layer(module)]:
                upward.append(f"{path.relative_to(ROOT)}:{line}: {written}  ({layer(module)} -> {layer(target)})")
    assert not upward, "imports of a layer above the importer's own:\n" + "\n".join(upward)


def test_entry_points_exist_and_nothing_imports_them():
    modules = module_files()
    assert all(m in modules for m in ENTRY_POINTS), ENTRY_POINTS
    importers = [f"{path.relative_to(ROOT)}:{line}: {written}" for module, path in modules.items()
                 for line, written, target in imports_of(module, path, modules) if target in ENTRY_POINTS]
    assert not importers, "imports of an entry point:\n" + "\n".join(importers)


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def a_cycle(graph: dict[str, set[str]], component: list[str]) -> list[str]:
    """One circle through the component's first module (breadth-first back to it)."""
    members, start = set(component), component[0]
    parent: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(parent[path[-1]])
                    return [start] + path[::-1][1:] + [start]
                if w not in parent:
                    parent[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle in {component}")


def test_no_import_circles():
    graph, where = import_graph()
    modules = module_files()
    report = []
    for component in strongly_connected(graph):
        cycle = a_cycle(graph, component)
        steps = []
        for a, b in zip(cycle, cycle[1:], strict=False):
            line, written = where[(a, b)]
            steps.append(f"  {modules[a].relative_to(ROOT)}:{line}: {written}  ({a} -> {b})")
        report.append(" -> ".join(cycle) + "\n" + "\n".join(steps))
    assert not report, "import circles:\n" + "\n".join(report)


def test_the_checks_see_imports_inside_functions_relative_imports_and_package_inits(tmp_path, monkeypatch):
    """The checks above see what they claim to, on a throwaway tree: a function-local upward import, a circle of
    relative imports, and a circle closed through a package's ``__init__``."""
    for rel, text in {
        "quadrace/__init__.py": "",
        "quadrace/a.py": "def f():\n    from hil.x import y\n",
        "quadrace/b.py": "from . import c\n",
        "quadrace/c.py": "from .b import thing\n",
        "quadrace/pkg/__init__.py": "from quadrace.pkg.inner import thing\n",
        "quadrace/pkg/inner.py": "from quadrace.d import thing\n",
        "quadrace/d.py": "from quadrace.pkg.other import thing\n",  # runs quadrace/pkg/__init__.py first
        "quadrace/pkg/other.py": "",
        "hil/__init__.py": "",
        "hil/x.py": "y = 1\n",
    }.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    modules = module_files()
    assert [(line, target) for line, _, target in imports_of("quadrace.a", modules["quadrace.a"], modules)] \
        == [(2, "hil.x")]
    graph, _ = import_graph()
    assert strongly_connected(graph) == [["quadrace.b", "quadrace.c"],
                                         ["quadrace.d", "quadrace.pkg", "quadrace.pkg.inner"]]
    with pytest.raises(AssertionError, match=re.escape("quadrace/a.py:2: from hil.x import y  (quadrace -> hil)")):
        test_no_module_imports_a_layer_above_its_own()
    with pytest.raises(AssertionError, match=re.escape("quadrace.b -> quadrace.c -> quadrace.b")):
        test_no_import_circles()
