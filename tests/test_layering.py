"""The package's import direction: core modules never import the leaves."""

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "headrecon"
LEAVES = ("io", "render", "cli")
HEAVY = ("cv2", "pyrender", "onnxruntime", "h5py", "trimesh", "OpenGL", "kornia", "matplotlib")


def _top_level_imports(path: Path) -> set[str]:
    """Modules imported at module level (not inside functions)."""
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = "." * node.level + (node.module or "")
            names.add(base)
    return names


def test_core_does_not_import_leaves():
    offenders = []
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG)
        # the leaves themselves, and the package's entry points (__init__ re-exports,
        # __main__ runs the CLI)
        if rel.parts[0] in LEAVES or rel.name in ("__init__.py", "__main__.py") \
                and len(rel.parts) == 1:
            continue
        for name in _top_level_imports(path):
            stripped = name.lstrip(".")
            depth = len(name) - len(stripped)
            # resolve relative imports against the module's package
            pkg_parts = list(rel.parts[:-1])
            if depth:
                base = pkg_parts[: len(pkg_parts) - (depth - 1)] if depth > 1 else pkg_parts
                target = base + (stripped.split(".") if stripped else [])
            elif stripped.startswith("headrecon."):
                target = stripped.split(".")[1:]
            else:
                target = []
            if target and target[0] in LEAVES:
                offenders.append(f"{rel} imports {name}")
    assert not offenders, offenders


def test_import_headrecon_needs_only_torch_and_numpy():
    code = (
        "import sys, headrecon; "
        f"bad = [m for m in {HEAVY!r} if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import headrecon pulled in: {out.stdout.strip()}"
