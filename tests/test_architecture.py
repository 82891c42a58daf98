"""The import layering of docs/architecture.md: no import circle between the packages
and top-level modules of ehra (every import, at module level or inside a function,
counts), and the run description is parsed in one place."""

from __future__ import annotations

import ast
from pathlib import Path

import ehra

SRC = Path(ehra.__file__).parent


def _unit(module: str) -> str:
    """``ehra.sim.loop`` -> ``sim``; ``ehra.config`` -> ``config`` (a package or a top-level module)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, module: str):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("ehra."):
                    yield a.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.startswith("ehra"):
                if node.module is None or target == "ehra":  # from . import x
                    for a in node.names:
                        yield f"{target}.{a.name}"
                else:
                    yield target


def _graph() -> dict:
    graph: dict[str, set] = {}
    for path in SRC.rglob("*.py"):
        module = _module_name(path)
        if module == "ehra":
            continue  # the package's own re-exports
        src = _unit(module)
        for target in _imports(path, module):
            if target == "ehra" or target.count(".") == 0:
                continue
            dst = _unit(target)
            if dst != src:
                graph.setdefault(src, set()).add(dst)
    return graph


def _cycles(graph: dict) -> list:
    found, state = [], {}

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt):] + [nxt])
            elif state.get(nxt) is None:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if state.get(node) is None:
            visit(node, [])
    return found


def test_no_import_circle_between_packages():
    graph = _graph()
    assert "studies" in graph and "sim" in graph  # the scan found the imports
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_one_parser_of_a_run_description():
    """The reference and disturbance of a scenario table are built in ehra.scenario only."""
    owners = set()
    for path in SRC.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        for name in ("def build_reference", "def build_disturbance", "def _build_reference", "def _build_disturbance",
                     "def parse_scenario", "def _resolve_rig(", "def resolve_rig("):
            if name in text:
                owners.add(path.relative_to(SRC).as_posix())
    assert owners == {"scenario.py"}
