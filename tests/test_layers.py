"""The house's layers and sizes: src/comic's imports (those inside functions too) form no
circle, and no module imports from a layer above its own (only imports under `if TYPE_CHECKING:`
are exempt); no file or function grows past what a reader takes in at once.

    body, errors, arrays  <-  mocap  <-  sim  <-  tasks  <-  agents  <-  viz
        <-  experts, skills, data_commands  <-  studies  <-  bench, cli
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

LAYERS = (
    ("comic", "comic.errors", "comic.arrays", "comic.body"),
    ("comic.mocap",),
    ("comic.sim",),
    ("comic.tasks",),
    ("comic.agents",),
    ("comic.viz",),
    ("comic.experts", "comic.skills", "comic.data_commands"),
    ("comic.studies",),
    ("comic.bench", "comic.cli", "comic.entry"),
)
"""Lowest first: a module may import from its own layer and those below it."""


def modules() -> dict[str, Path]:
    out = {}
    for path in (SRC / "comic").rglob("*.py"):
        parts = path.relative_to(SRC).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imported(module: str, path: Path, node: ast.Import | ast.ImportFrom, known: set) -> set:
    """The comic modules that `node` (in `module`, at `path`) imports."""
    if isinstance(node, ast.Import):
        return {a.name for a in node.names if a.name in known}
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    if node.level:
        parts = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(parts + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    out = set()
    for alias in node.names:
        name = f"{base}.{alias.name}"
        out |= {name} if name in known else {base} if base in known else set()
    return out


def import_graph() -> dict[str, set[str]]:
    """comic module -> the comic modules it imports at run time (not under TYPE_CHECKING)."""
    found = modules()
    graph = {}
    for module, path in found.items():
        tree = ast.parse(path.read_text())
        type_only = {
            id(n)
            for block in ast.walk(tree)
            if isinstance(block, ast.If) and "TYPE_CHECKING" in ast.unparse(block.test)
            for n in ast.walk(block)
        }
        graph[module] = {
            target
            for node in ast.walk(tree)
            if isinstance(node, ast.Import | ast.ImportFrom) and id(node) not in type_only
            for target in _imported(module, path, node, set(found))
            if target != module
        }
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def layer(module: str) -> int:
    """The layer of `module`: that of the longest prefix LAYERS names."""
    best, depth = -1, -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and name.count(".") > depth:
                best, depth = i, name.count(".")
    assert best >= 0, f"{module} is in no layer: add it to LAYERS"
    return best


def test_no_import_circles():
    assert circles(import_graph()) == []


def test_no_import_from_a_higher_layer():
    graph = import_graph()
    upward = sorted(
        f"{m} -> {t}" for m, targets in graph.items() for t in targets if layer(t) > layer(m)
    )
    assert upward == []


def test_the_check_finds_a_circle_and_an_upward_import():
    """The checks can fail: a made-up graph with a circle and an arrow from tasks up to viz."""
    graph = {"comic.tasks.a": {"comic.viz.b"}, "comic.viz.b": {"comic.tasks.a"}}
    assert circles(graph) == [["comic.tasks.a", "comic.viz.b"]]
    assert layer("comic.tasks.a") < layer("comic.viz.b")


MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80


def test_files_and_functions_stay_small():
    """No file in src over 600 lines and no function over 80: a reader sees a unit at once."""
    too_long = []
    for module, path in sorted(modules().items()):
        text = path.read_text()
        if text.count("\n") > MAX_FILE_LINES:
            too_long.append(f"{module}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1  # type: ignore[operator]
                if length > MAX_FUNCTION_LINES:
                    too_long.append(f"{module}.{node.name}: {length} lines")
    assert too_long == []
