"""The import graph of `app/`: layers import only downward, and no module takes part in a circle.

From the bottom: ``core`` imports nothing of ours; ``geometry`` (pure numpy) and
``detection`` (runs models); ``camera`` (the profile) and ``tracking``; ``pipeline`` and the
build tools in ``models``; ``calibration``, ``evaluation``, ``events`` and ``sources``; the
routes in ``api``; the uvicorn glue in ``server`` that serves them; ``cli`` on top.
Packages of one floor do not import each other either, so each can change without the
one beside it.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

from support import REPO

APP = REPO / "app"

#: Each top-level part of ``app`` and its floor; a module may import only lower floors.
FLOORS: dict[str, int] = {
    "core": 0, "schemas": 1,
    "geometry": 2, "detection": 2,
    "camera": 3, "tracking": 3,
    "pipeline": 4, "models": 4,
    "calibration": 5, "evaluation": 5, "events": 5, "sources": 5, "fleet": 5,
    "api": 6, "web": 6,
    "server": 7, "client": 7,
    "cli": 8,
    "__main__": 9,
}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(name: str) -> str | None:
    """The longest prefix of a dotted name that is a module or package of ours."""
    parts = name.split(".")
    while len(parts) > 1:
        base = REPO.joinpath(*parts)
        if base.with_suffix(".py").is_file() or (base / "__init__.py").is_file():
            return ".".join(parts)
        parts.pop()
    return None


def imports(path: Path) -> Iterator[tuple[str, int]]:
    """(module of ours, line) for every import statement in a file, lazy ones included."""
    here = module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                prefix = package[: len(package) - node.level + 1]
                base = ".".join([*prefix, base] if base else prefix)
            names = [f"{base}.{alias.name}" for alias in node.names] or [base]
        else:
            continue
        for name in names:
            if name.startswith("app."):
                target = _resolve(name)
                if target is not None:
                    yield target, node.lineno


def graph() -> dict[str, dict[str, int]]:
    edges: dict[str, dict[str, int]] = {}
    for path in sorted(APP.rglob("*.py")):
        source = module_name(path)
        edges[source] = {t: line for t, line in imports(path) if t != source and t != "app"}
    return edges


def floor(module: str) -> tuple[str, int]:
    part = module.split(".")[1] if "." in module else "__main__"
    assert part in FLOORS, f"{module}: top-level part {part!r} has no floor in FLOORS"
    return part, FLOORS[part]


def upward(edges: dict[str, dict[str, int]]) -> list[str]:
    """Every import from a part of ``app`` to another part on the same or a higher floor."""
    wrong = []
    for source, targets in edges.items():
        part, level = floor(source)
        for target, line in targets.items():
            other, other_level = floor(target)
            if other != part and other_level >= level:
                wrong.append(f"{source}:{line} imports {target} ({other} is floor "
                             f"{other_level}, {part} is floor {level})")
    return sorted(wrong)


def circles(edges: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in edges.get(node, {}):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in list(edges):
        if node not in index:
            visit(node)
    return found


def test_every_import_goes_down() -> None:
    wrong = upward(graph())
    assert not wrong, "imports that do not go down:\n" + "\n".join(wrong)


def test_no_module_imports_itself_round_a_circle() -> None:
    found = circles(graph())
    assert not found, "import circles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_the_checks_see_a_wrong_import_and_a_circle() -> None:
    edges = {"app.core.config": {"app.api.app": 3}, "app.api.app": {"app.core.config": 1},
             "app.pipeline.a": {"app.pipeline.b": 1}, "app.pipeline.b": {"app.pipeline.a": 1}}
    assert upward(edges) == [
        "app.core.config:3 imports app.api.app (api is floor 6, core is floor 0)"]
    assert sorted(circles(edges)) == [["app.api.app", "app.core.config"],
                                      ["app.pipeline.a", "app.pipeline.b"]]
