"""The package layout (docs/architecture.md): imports point only down the stages.

The graph is read from the source (every import, including those inside functions), so a
lazy import that hides a cycle from Python's loader is still a cycle here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "facegen"

# Bottom to top. A folder may import its own modules and any folder of a lower rank; folders
# of one rank (shape and texture) are siblings and import neither each other nor anything above.
STAGES: tuple[tuple[str, ...], ...] = (
    ("core",),
    ("io",),
    ("meshops",),
    ("render",),
    ("template",),
    ("data",),
    ("shape", "texture"),
    ("interior",),
    ("hair",),
    ("assets",),
    ("run",),
    ("studio",),
    ("commands",),
    ("",),  # the package itself: the lazy public API and `python -m facegen`
)
RANK = {folder: rank for rank, names in enumerate(STAGES) for folder in names}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def folder(module: str) -> str:
    """'facegen.run.batch' -> 'run'; the package's own modules -> ''."""
    parts = module.split(".")
    if len(parts) == 1 or not (PACKAGE / parts[1]).is_dir():
        return ""
    return parts[1]


def import_graph() -> dict[str, dict[str, list[str]]]:
    """{module: {imported facegen module: [names taken from it]}}."""
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph: dict[str, dict[str, list[str]]] = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = graph.setdefault(name, {})
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] == "facegen":
                        edges.setdefault(alias.name, [])
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target.split(".")[0] != "facegen":
                    continue
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    if sub in modules:  # `from . import kit`: the module itself
                        edges.setdefault(sub, [])
                    else:
                        edges.setdefault(target, []).append(alias.name)
    return graph


def cycles(graph: dict[str, dict[str, list[str]]]) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan), or a node importing itself."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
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
            if len(component) > 1 or v in graph.get(v, {}):
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_every_folder_has_a_stage(graph):
    unplaced = sorted({folder(m) for m in graph} - set(RANK))
    assert not unplaced, f"folders with no stage in STAGES (and docs/architecture.md): {unplaced}"


def test_no_import_cycles_between_modules(graph):
    assert cycles(graph) == []


def test_no_import_cycles_between_folders(graph):
    folders: dict[str, dict[str, list[str]]] = {}
    for a, edges in graph.items():
        for b in edges:
            if folder(a) != folder(b):
                folders.setdefault(folder(a), {}).setdefault(folder(b), [])
    assert cycles(folders) == []


def test_imports_point_only_down_the_stages(graph):
    upward = [f"{a} -> {b}" for a, edges in graph.items() for b in edges
              if folder(a) != folder(b) and RANK[folder(b)] >= RANK[folder(a)]]
    assert upward == []


def test_no_private_names_imported_across_modules(graph):
    private = [f"{a} takes {name} from {b}" for a, edges in graph.items() for b, names in edges.items()
               for name in names if name.startswith("_") and not name.startswith("__") and b != a]
    assert private == []


def test_the_checker_sees_cycles_and_upward_imports():
    toy = {"facegen.io.a": {"facegen.io.b": []}, "facegen.io.b": {"facegen.io.a": []},
           "facegen.io.c": {"facegen.run.d": []}, "facegen.run.d": {}}
    assert cycles(toy) == [["facegen.io.a", "facegen.io.b"]]
    assert RANK[folder("facegen.run.d")] > RANK[folder("facegen.io.c")]
    assert folder("facegen.__main__") == "" and folder("facegen") == ""
