"""``headrecon models build``: the streaming build (the default) against ``--in-memory``,
and the errors that name the offending mesh file."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from headrecon import Mesh, PCAModel
from headrecon.cli.main import main
from headrecon.io import load_model, write_mesh
from headrecon.registration import SimilarityTransform
from tests.helpers import grid_faces

SIDE = 7


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """23 posed samples of a rank-4 grid model as double-precision binary PLY."""
    rng = np.random.default_rng(17)
    root = tmp_path_factory.mktemp("stream-build")
    gx, gy = np.meshgrid(np.linspace(0, 100, SIDE), np.linspace(0, 120, SIDE))
    mean = np.stack([gx.ravel(), gy.ravel(), 15 * np.sin(gx.ravel() / 30)], 1)
    u, _ = np.linalg.qr(rng.normal(size=(3 * SIDE * SIDE, 4)))
    faces = grid_faces(SIDE, SIDE)
    model = PCAModel(mean, u, np.array([30.0, 12.0, 5.0, 2.0]), faces)
    for i, s in enumerate(model.sample(23, torch.Generator().manual_seed(1))):
        q, _ = np.linalg.qr(np.eye(3) + 0.2 * rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        pose = SimilarityTransform(q, rng.normal(size=3) * 50)
        write_mesh(Mesh(pose.apply(s), faces), root / f"m{i:02d}.ply", double=True)
    return root, faces


def test_streaming_build_equals_in_memory_build(meshes, tmp_path, capsys):
    root, _ = meshes
    common = [str(root), "--components", "4", "--json"]
    assert main(["models", "build", *common, "-o", str(tmp_path / "s.npz"),
                 "--batch-size", "5", "--block-size", "8"]) == 0
    assert main(["models", "build", *common, "-o", str(tmp_path / "m.npz"),
                 "--in-memory"]) == 0
    s, m = load_model(tmp_path / "s.npz"), load_model(tmp_path / "m.npz")
    # float64 files, the same float64 algorithm: only the summation order differs.
    np.testing.assert_allclose(s.shape.mean, m.shape.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(s.shape.variances, m.shape.variances, rtol=1e-9)
    dots = np.abs((s.shape.basis * m.shape.basis).sum(0))
    np.testing.assert_allclose(dots, 1.0, atol=1e-8)
    build = s.info.extra["build"]
    assert build["streaming"] and build["gpa_converged"] and build["n_meshes"] == 23
    assert not m.info.extra["build"]["streaming"]
    cfg = json.loads((tmp_path / "models-build.config.json").read_text())
    assert cfg["config"]["in_memory"] is True  # the last run's
    capsys.readouterr()


def test_build_names_a_mesh_on_another_topology(meshes, tmp_path, capsys):
    root, faces = meshes
    bad = tmp_path / "in"
    bad.mkdir()
    for p in sorted(root.glob("*.ply"))[:5]:
        (bad / p.name).write_bytes(p.read_bytes())
    flipped = faces[:, [0, 2, 1]]
    write_mesh(Mesh(np.random.default_rng(0).normal(size=(SIDE * SIDE, 3)), flipped),
               bad / "m03.ply")
    write_mesh(Mesh(np.zeros((10, 3)), np.array([[0, 1, 2]])), bad / "m04.ply")
    out = tmp_path / "x.npz"
    # one batch holds both: every bad mesh of the batch is named
    assert main(["models", "build", str(bad), "-o", str(out), "--batch-size", "5"]) == 2
    err = capsys.readouterr().err
    assert "m03.ply: expected the same face list as the template" in err
    assert f"m04.ply: expected {SIDE * SIDE} vertices, got 10" in err
    assert not out.exists()


def test_build_names_a_mesh_with_nan(meshes, tmp_path, capsys):
    root, faces = meshes
    bad = tmp_path / "in"
    bad.mkdir()
    for p in sorted(root.glob("*.ply"))[:4]:
        (bad / p.name).write_bytes(p.read_bytes())
    v = np.ones((SIDE * SIDE, 3))
    v[5, 2] = np.nan
    # the PLY writer takes any Mesh-like; build one without the Mesh's finiteness check
    from headrecon.io.mesh_io import write_ply

    class _Raw:
        n_vertices, n_faces = len(v), len(faces)
        vertices, colors, uv, uv_faces = v, None, None, None

    _Raw.faces = faces
    write_ply(_Raw(), bad / "m02.ply")
    out = tmp_path / "x.npz"
    assert main(["models", "build", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "m02.ply" in err and "NaN" in err, err
    line = next(x for x in err.splitlines() if "m02.ply" in x).strip()
    assert line.count("m02.ply") == 1 and "FileFormatError" not in line, line
    assert not out.exists()


def test_build_rejects_bad_sizes(meshes, tmp_path, capsys):
    root, _ = meshes
    assert main(["models", "build", str(root), "-o", str(tmp_path / "x.npz"),
                 "--batch-size", "0"]) == 2
    assert "--batch-size: expected >= 1, got 0" in capsys.readouterr().err
