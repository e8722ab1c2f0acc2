"""One-way dependencies: no import cycles among depthformer's modules.

The import graph is read from the source with :mod:`ast`, function-local imports included (a
local import that closes a cycle only hides it until the function runs). An edge goes from a
module to each depthformer module it names; the implicit import of a parent package is not an
edge (every submodule would otherwise form a cycle with an ``__init__`` that re-exports it).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Source folder → dotted package it is installed as (``kernels/`` is ``depthformer.kernels``).
PACKAGES = {ROOT / "depthformer": "depthformer", ROOT / "kernels": "depthformer.kernels"}


def module_files() -> dict[str, Path]:
    """Dotted module name → source file, for every module of the installed package."""
    modules: dict[str, Path] = {}
    for folder, package in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join([package, *parts])] = path
    return modules


def _resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of ``name`` that is one of ``modules`` (``None``: not ours)."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The depthformer modules that ``module`` imports anywhere in its file.

    Args:
        module: dotted name of the importing module.
        path: its source file.
        modules: every known module (from :func:`module_files`).

    Returns:
        Dotted names of the imported depthformer modules, ``module`` itself excluded.
    """
    is_package = path.name == "__init__.py"
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, *([base] if base else [])])
            # ``from pkg import sub`` imports the submodule ``pkg.sub`` when there is one.
            targets = [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for target in targets:
            resolved = _resolve(target, modules)
            if resolved is not None and resolved != module:
                found.add(resolved)
    return found


def import_graph() -> dict[str, set[str]]:
    """Module → the depthformer modules it imports."""
    modules = module_files()
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    counter = [0]

    def visit(node: str) -> None:
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph.get(node, ())):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(components)


def test_find_cycles_sees_a_cycle_through_a_local_import(tmp_path) -> None:
    package = tmp_path / "depthformer"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from depthformer import b\n")
    (package / "b.py").write_text("def f():\n    from depthformer.a import thing\n")
    (package / "c.py").write_text("from . import a\n")
    modules = {
        "depthformer": package / "__init__.py",
        "depthformer.a": package / "a.py",
        "depthformer.b": package / "b.py",
        "depthformer.c": package / "c.py",
    }
    graph = {name: imports_of(name, path, modules) for name, path in modules.items()}
    assert graph["depthformer.c"] == {"depthformer.a"}
    assert find_cycles(graph) == [["depthformer.a", "depthformer.b"]]


def test_graph_covers_the_package() -> None:
    graph = import_graph()
    assert "depthformer.kernels.launch" in graph
    assert "depthformer.kernels.launch" in graph["depthformer.ops.triton_backend"] or (
        "depthformer.kernels" in graph["depthformer.ops.triton_backend"]
    )


def test_no_import_cycles() -> None:
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles among depthformer's modules:\n" + "\n".join(
        " <-> ".join(cycle) for cycle in cycles
    )
