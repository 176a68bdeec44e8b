"""Function-local imports in a package, and those of a module the file imports at top level.

A local ``from M import x`` (or ``import M``) "repeats" a top-level import when the same
file already imports from ``M`` (resolved to its absolute name) at module level, outside a
function: ``M`` is loaded with the file, so the local import buys no laziness.

Usage: ``python benchmarks/experiments/local_imports.py headrecon [-v]`` (``-v``: list them).
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path


def _modules(path: Path, node: ast.Import | ast.ImportFrom, root: Path) -> list[str]:
    """Absolute module names that ``node`` (in file ``path`` of package ``root``) imports."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level == 0:
        return [node.module or ""]
    package = list(path.relative_to(root.parent).with_suffix("").parts)[:-1]
    base = package[: len(package) - (node.level - 1)]
    return [".".join(base + ([node.module] if node.module else []))]


def count(root: Path) -> tuple[int, list[str]]:
    """(number of function-local imports, ``file:line: modules`` of the repeating ones)."""
    root = root.resolve()
    local: set[tuple[Path, int]] = set()
    repeats = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        top: set[str] = set()
        for node in tree.body:
            block = node.body if isinstance(node, ast.Try) else [node]
            for n in block:
                if isinstance(n, ast.Import | ast.ImportFrom):
                    top.update(_modules(path, n, root))
        for fn in ast.walk(tree):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, ast.Import | ast.ImportFrom):
                    continue
                if (path, node.lineno) in local:  # a nested function's, seen already
                    continue
                local.add((path, node.lineno))
                same = sorted(set(_modules(path, node, root)) & top)
                if same:
                    repeats.append(f"{path.relative_to(root.parent)}:{node.lineno}: {same}")
    return len(local), repeats


if __name__ == "__main__":
    n, repeats = count(Path(sys.argv[1]))
    print(f"function-local imports: {n}")
    print(f"of them from a module the same file imports at top level: {len(repeats)}")
    if "-v" in sys.argv:
        print("\n".join(repeats))
