"""Fixtures for render tests: an offscreen renderer (skipped without OpenGL outside CI),
ICT-FaceKit's neutral head, and a folder for images worth looking at."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from headrecon.errors import DependencyError
from headrecon.mesh import Mesh

from ..conftest import REPO, unavailable


def read_obj_mm(path: Path, scale: float = 10.0) -> Mesh:
    """Vertices in file order (cm -> mm) and fan-triangulated faces of an OBJ file.

    A deliberately small parser so these tests do not depend on the io package."""
    verts, faces = [], []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
    return Mesh(np.asarray(verts) * scale, np.asarray(faces, dtype=np.int64))


@pytest.fixture(scope="session")
def make_renderer():
    """``make_renderer(w, h, supersample=1)``; renderers are closed at session end."""
    from headrecon.render import Renderer

    made = []

    def factory(width: int, height: int, supersample: int = 1):
        try:
            r = Renderer(width, height, supersample=supersample)
        except DependencyError as exc:
            unavailable(f"no offscreen OpenGL: {exc}")
        made.append(r)
        return r

    yield factory
    for r in made:
        r.close()


@pytest.fixture(scope="session")
def ict_neutral(ict_dir) -> Mesh:
    return read_obj_mm(ict_dir / "generic_neutral_mesh.obj")


@pytest.fixture(scope="session")
def ict_landmark_ids(ict_dir) -> np.ndarray:
    import json

    return np.asarray(
        json.loads((ict_dir / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    )


@pytest.fixture(scope="session")
def outputs_dir() -> Path:
    """Where tests leave pictures to look at (ignored by git)."""
    out = Path(os.environ.get("HEADRECON_TEST_OUTPUTS", REPO / ".cache" / "test-outputs"))
    out.mkdir(parents=True, exist_ok=True)
    return out
