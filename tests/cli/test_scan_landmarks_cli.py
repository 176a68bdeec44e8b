"""``headrecon scan-landmarks``: a scan in, the landmark JSON ``register --landmarks`` reads out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.errors import DependencyError
from headrecon.io import read_mesh, write_mesh
from headrecon.mesh import Mesh

from ..conftest import unavailable


def _gl_or_skip():
    from headrecon.render import Renderer

    try:
        Renderer(8, 8).close()
    except DependencyError as exc:
        unavailable(f"no offscreen OpenGL: {exc}")


def test_a_scan_without_a_face_writes_nothing_and_exits_1(tmp_path, landmark_cache, capsys):
    import trimesh

    _gl_or_skip()
    s = trimesh.creation.box(extents=(120.0, 160.0, 90.0))
    write_mesh(Mesh(np.asarray(s.vertices), np.asarray(s.faces)), tmp_path / "box.ply")
    out = tmp_path / "lm.json"
    rc = main(["scan-landmarks", str(tmp_path / "box.ply"), "-o", str(out), "--no-ears",
               "--directions", "2",
               "--cache-dir", str(landmark_cache), "--json"])
    assert rc == 1
    assert not out.exists()
    summary = json.loads(capsys.readouterr().out)
    assert summary["detected"] is False and summary["reason"]


@pytest.mark.slow
def test_scan_landmarks_then_register_with_them(tmp_path, landmark_cache):
    """A painted synthetic test head (another topology than the model) as a PLY scan:
    the JSON has the 68 iBUG and the ear points as [x, y, z] mm near the truth (inner
    iBUG median within 3 mm; see tests/render/test_scan_landmarks.py), and ``register``
    accepts it as the target's landmarks."""
    _gl_or_skip()
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.rng import make_generator
    from headrecon.synthetic import default_models

    d = default_models()
    t = d.template("test")
    mesh = d.test_head_mesh(3, "test")
    c = face_feature_colors(mesh.vertices, t.landmarks,
                            skin_colors(mesh.n_vertices, sample_skin_tone(make_generator(2))))
    write_mesh(mesh.with_colors(c), tmp_path / "scan.ply")
    out = tmp_path / "lm" / "scan.json"
    rc = main(["scan-landmarks", str(tmp_path / "scan.ply"), "-o", str(out), "--model",
               "synthetic-head", "--overlay", str(tmp_path / "overlay.png"),
               "--cache-dir", str(landmark_cache)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert all(isinstance(v, list) and len(v) == 3 for v in data.values())
    assert {f"ibug{i:02d}" for i in range(1, 69)} <= set(data)
    assert sum(k.startswith("ear_") for k in data) >= 30
    truth = dict(zip(t.landmarks.names, t.landmarks.positions(mesh.vertices), strict=True))
    inner = [np.linalg.norm(np.asarray(data[f"ibug{i:02d}"]) - truth[f"ibug{i:02d}"])
             for i in range(18, 69)]
    assert np.median(inner) < 3.0
    assert (tmp_path / "overlay.png").stat().st_size > 0
    assert (out.parent / "scan-landmarks.config.json").exists()
    reg = tmp_path / "reg.ply"
    rc = main(["register", "synthetic-head", str(tmp_path / "scan.ply"), "-o", str(reg),
               "--landmarks", "-", str(out), "--stiffness", "50,10", "--max-iterations", "3"])
    assert rc == 0
    assert read_mesh(reg).n_vertices == 5761
