"""Count the architecture figures of issue 21 on ``src/ehra``.

    python scripts/arch_counts.py            # the five counts, one a line
    python scripts/arch_counts.py --detail   # and what each count is made of

The counts: import cycles between modules (every ``ehra.*`` module its own node, not
folded into packages; imports inside ``if TYPE_CHECKING:`` do not run and do not
count; every other import does, at module level or inside a function), given as the
number of strongly connected components of more than one module and the modules in
them; modules over 500 lines; pairs of duplicated blocks of six or more lines (the
``duplicates`` tool on ``src/``, when it is on PATH); import statements inside
functions; names starting with ``_`` imported from another ehra module.

``tests/test_architecture.py`` imports the graph functions from here, so the counts and
the test read the code the same way.
"""

from __future__ import annotations

import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "ehra"


class Import(NamedTuple):
    """One ``ehra`` import: who imports, which module, which names, and where."""

    importer: str
    target: str
    names: tuple
    in_function: bool
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_module(name: str) -> bool:
    rel = Path(*name.split(".")[1:]) if "." in name else Path()
    return (SRC / rel).with_suffix(".py").is_file() or (SRC / rel / "__init__.py").is_file()


def _type_checking_lines(tree) -> set:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for sub in node.body:
                for n in ast.walk(sub):
                    if hasattr(n, "lineno"):
                        lines.add(n.lineno)
    return lines


def _function_lines(tree) -> set:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            for n in ast.walk(node):
                if hasattr(n, "lineno") and n is not node:
                    lines.add(n.lineno)
    return lines


def all_imports(path: Path):
    """Every import statement of a file: (node, in_function, in_type_checking)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    tc, fn = _type_checking_lines(tree), _function_lines(tree)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, node.lineno in fn, node.lineno in tc


def ehra_imports(path: Path):
    """The ``ehra`` imports of one file (``TYPE_CHECKING`` blocks left out)."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node, in_fn, in_tc in all_imports(path):
        if in_tc:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "ehra" or a.name.startswith("ehra."):
                    yield Import(module, a.name, (), in_fn, node.lineno)
            continue
        if node.level:
            base = package.split(".")
            base = base[: len(base) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
        else:
            target = node.module or ""
        if not (target == "ehra" or target.startswith("ehra.")):
            continue
        plain = []
        for a in node.names:
            sub = f"{target}.{a.name}"
            if _is_module(sub):  # from ehra.sim import loop: the module ehra.sim.loop
                yield Import(module, sub, (), in_fn, node.lineno)
            else:
                plain.append(a.name)
        if plain:
            yield Import(module, target, tuple(plain), in_fn, node.lineno)


def files():
    return sorted(SRC.rglob("*.py"))


def module_graph() -> dict:
    """importer -> set of imported ehra modules (``ehra`` itself, the re-export facade, left out)."""
    graph: dict[str, set] = {}
    for path in files():
        for imp in ehra_imports(path):
            if imp.target == "ehra" or imp.target == imp.importer:
                continue
            graph.setdefault(imp.importer, set()).add(imp.target)
    return graph


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    nodes = sorted(set(graph) | {d for v in graph.values() for d in v})

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in nodes:
        if v not in index:
            visit(v)
    return sorted(out)


def long_modules(limit: int = 500) -> list:
    out = []
    for path in files():
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > limit:
            out.append((path.relative_to(SRC).as_posix(), n))
    return out


def function_imports() -> list:
    """(file, line, the import) of every import statement inside a function."""
    out = []
    for path in files():
        for node, in_fn, _ in all_imports(path):
            if in_fn:
                out.append((path.relative_to(SRC).as_posix(), node.lineno, ast.unparse(node)))
    return out


def private_imports() -> list:
    """(importer, module, name) of every ``_name`` imported from another ehra module."""
    out = []
    for path in files():
        for imp in ehra_imports(path):
            for name in imp.names:
                if name.startswith("_") and not name.startswith("__") and imp.target != imp.importer:
                    out.append((imp.importer, imp.target, name))
    return sorted(set(out))


def duplicate_pairs():
    """The number of pairs the ``duplicates`` tool reports on src/ (None without the tool)."""
    if shutil.which("duplicates") is None:
        return None
    res = subprocess.run(["duplicates", "--repo", str(ROOT / "src"), "--most", "1", "--seconds", "120"],
                         capture_output=True, text=True, check=False)
    first = res.stdout.strip().splitlines()[0] if res.stdout.strip() else ""
    m = re.search(r"(\d+)\s+pair", first)
    return (int(m.group(1)) if m else 0), first


def main(argv=None) -> int:
    detail = "--detail" in (argv if argv is not None else sys.argv[1:])
    cyc = cycles(module_graph())
    longs = long_modules()
    fimps = function_imports()
    privs = private_imports()
    dups = duplicate_pairs()
    print(f"import cycles (SCCs of >1 module): {len(cyc)} ({sum(map(len, cyc))} modules)")
    print(f"modules over 500 lines: {len(longs)}")
    print(f"duplicated blocks (pairs, >= 6 lines): {dups[0] if dups else 'n/a'}  [{dups[1] if dups else ''}]")
    print(f"function-level imports: {len(fimps)}")
    print(f"private cross-module imports: {len(privs)} ({len({p[2] for p in privs})} distinct names)")
    if detail:
        for c in cyc:
            print("  cycle:", " ".join(c))
        for f, n in longs:
            print(f"  long: {f} {n}")
        for p in privs:
            print("  private:", *p)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
