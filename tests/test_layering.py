"""The package's import direction, checked on every import statement of every module.

- The core (everything but the leaves ``io``, ``render``, ``cli`` and the package's entry
  points ``headrecon/__init__.py`` and ``headrecon/__main__.py``) never imports a leaf,
  not even inside a function: a leaf the core needs is a sign to move the code.
- Heavy optional dependencies are imported by the core only inside functions, and only
  where :data:`LAZY_OPTIONAL` lists the pair (module, dependency).
- ``import headrecon`` loads none of them.
"""

import ast
import subprocess
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "headrecon"
LEAVES = ("io", "render", "cli")
ENTRY_POINTS = ("__init__.py", "__main__.py")  # of the top-level package only
HEAVY = ("cv2", "pyrender", "onnxruntime", "h5py", "trimesh", "OpenGL", "kornia",
         "matplotlib", "ray")

# (core module, optional dependency) pairs imported lazily, inside a function; each says
# where it is used. An entry that no longer matches an import fails the test too.
LAZY_OPTIONAL = {
    ("_opengl", "pyrender"): "import_pyrender, the one place that loads pyrender",
    ("camera.pinhole", "kornia"): "kornia_camera",
    ("camera.pnp", "cv2"): "solve_pnp",
    ("ears.crop", "cv2"): "warping an ear crop",
    ("evaluation.plots", "matplotlib"): "CED plots",
    ("landmarks2d._onnx", "onnxruntime"): "running the converted landmark networks",
    ("landmarks2d.crop", "cv2"): "warping a face crop",
    ("mesh", "trimesh"): "Mesh.to_trimesh",
    ("runner", "ray"): "batches on a local Ray or a cluster (the optional ray extra)",
}

def _modules():
    """(dotted name relative to headrecon, path, is_core) of every module."""
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        name = ".".join(parts)
        core = rel.parts[0] not in LEAVES and not (len(rel.parts) == 1
                                                   and rel.name in ENTRY_POINTS)
        yield name, path, core


def _imports(path: Path):
    """(absolute module name, line, inside a function) of every import statement.

    ``from pkg import name`` yields both ``pkg`` and ``pkg.name`` (the name may be a
    submodule: ``from . import io``); relative imports are resolved against the module's
    package.
    """
    rel = path.relative_to(PKG)
    package = ["headrecon", *rel.parts[:-1]]  # __package__ (also for an __init__.py)
    yield from _imports_in(path.read_text(), package, str(rel))


def _imports_in(source: str, package: list[str], filename: str = "<source>"):
    tree = ast.parse(source, filename=filename)
    in_function: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            in_function.update(id(n) for n in ast.walk(node) if n is not node)
    for node in ast.walk(tree):
        inside = id(node) in in_function
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno, inside
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                assert base, f"{filename}:{node.lineno}: relative import beyond the package"
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            yield module, node.lineno, inside
            for alias in node.names:  # the name may be a submodule (``from . import io``)
                yield f"{module}.{alias.name}", node.lineno, inside


def test_the_walker_finds_local_and_relative_imports():
    source = (
        "from .. import render\n"
        "from . import contour\n"
        "import headrecon.io.native as native\n"
        "def f():\n"
        "    from ..io import load_model\n"
        "    import cv2.aruco\n"
        "    g = lambda: __import__('x')\n"
        "class C:\n"
        "    import kornia\n"
        "    def m(self):\n"
        "        from ...mesh import Mesh\n"
    )
    got = set(_imports_in(source, ["headrecon", "fitting", "sub"]))
    assert got == {
        ("headrecon.fitting", 1, False), ("headrecon.fitting.render", 1, False),
        ("headrecon.fitting.sub", 2, False), ("headrecon.fitting.sub.contour", 2, False),
        ("headrecon.io.native", 3, False),
        ("headrecon.fitting.io", 5, True), ("headrecon.fitting.io.load_model", 5, True),
        ("cv2.aruco", 6, True),
        ("kornia", 9, False),  # a class body runs at import time
        ("headrecon.mesh", 11, True), ("headrecon.mesh.Mesh", 11, True),
    }
    assert ("headrecon.io", 1, False) in set(_imports_in("from . import io", ["headrecon"]))


def test_core_never_imports_a_leaf():
    offenders: dict[str, str] = {}
    for _name, path, core in _modules():
        if not core:
            continue
        for module, line, inside in _imports(path):
            parts = module.split(".")
            if parts[0] == "headrecon" and len(parts) > 1 and parts[1] in LEAVES:
                where = "inside a function" if inside else "at module level"
                # one report per statement (``from ..render import A, B`` yields three names)
                offenders.setdefault(f"headrecon/{path.relative_to(PKG)}:{line}",
                                     f"imports {module} ({where})")
    assert not offenders, "the core imports a leaf:\n" + "\n".join(
        f"{k} {v}" for k, v in offenders.items())


def test_heavy_dependencies_are_lazy_and_listed():
    offenders, used = [], set()
    for name, path, core in _modules():
        if not core:
            continue
        for module, line, inside in _imports(path):
            dep = module.split(".")[0]
            if dep not in HEAVY:
                continue
            where = f"headrecon/{path.relative_to(PKG)}:{line}"
            if not inside:
                offenders.append(f"{where} imports {module} at module level")
            elif (name, dep) not in LAZY_OPTIONAL:
                offenders.append(f"{where} imports {module}: not in LAZY_OPTIONAL")
            else:
                used.add((name, dep))
    stale = sorted(set(LAZY_OPTIONAL) - used)
    assert not offenders, "\n".join(offenders)
    assert not stale, f"LAZY_OPTIONAL entries that match no import (remove them): {stale}"


def test_import_headrecon_needs_only_torch_and_numpy():
    code = (
        "import sys, headrecon; "
        f"bad = [m for m in {HEAVY!r} if m in sys.modules]; "
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"import headrecon pulled in: {out.stdout.strip()}"
