"""``headrecon register`` and ``headrecon models build`` end to end."""

import json

import numpy as np
import torch

from headrecon import Mesh, PCAModel
from headrecon.cli.main import main
from headrecon.io import load_model, read_mesh, write_mesh
from headrecon.registration.testing import registration_problem

from ..helpers import grid_faces


def test_register_command_recovers_the_synthetic_truth(tmp_path, capsys):
    pb = registration_problem(source_subdiv=3, target_subdiv=4, n_landmarks=16)
    write_mesh(pb["source"], tmp_path / "src.ply")
    write_mesh(pb["target"], tmp_path / "tgt.ply")
    names = [f"p{i}" for i in range(len(pb["source_landmarks"]))]
    (tmp_path / "src.json").write_text(json.dumps(
        {n: int(i) for n, i in zip(names, pb["source_landmarks"], strict=True)}))
    (tmp_path / "tgt.json").write_text(json.dumps(
        {n: p.tolist() for n, p in zip(names, pb["target_landmarks"], strict=True)}))
    out = tmp_path / "out" / "registered.ply"
    rc = main(["register", str(tmp_path / "src.ply"), str(tmp_path / "tgt.ply"), "-o", str(out),
               "--landmarks", str(tmp_path / "src.json"), str(tmp_path / "tgt.json"), "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["landmarks"] == len(names)
    reg = read_mesh(out)
    assert reg.n_vertices == pb["source"].n_vertices
    np.testing.assert_array_equal(reg.faces, pb["source"].faces)
    err = np.linalg.norm(reg.vertices - pb["truth"], axis=1).mean()
    # Coarse 411-vertex source: the same algorithm as test_nricp, error well under 2 %.
    assert err < 0.02 * pb["source"].bbox_diagonal, err
    cfg = json.loads((out.parent / "register.config.json").read_text())
    assert cfg["config"]["nicp"]["stiffness"][0] == 50.0
    assert summary["landmark_error_max_mm"] < 0.5


def test_register_command_reports_bad_landmark_files(tmp_path, capsys):
    pb = registration_problem(source_subdiv=2, target_subdiv=3, n_landmarks=8)
    write_mesh(pb["source"], tmp_path / "src.obj")
    write_mesh(pb["target"], tmp_path / "tgt.obj")
    (tmp_path / "bad.json").write_text("[1, 2, 3]")
    rc = main(["register", str(tmp_path / "src.obj"), str(tmp_path / "tgt.obj"),
               "-o", str(tmp_path / "o.obj"), "--landmarks", str(tmp_path / "bad.json"),
               str(tmp_path / "bad.json")])
    assert rc == 2
    assert "bad.json" in capsys.readouterr().err
    assert not (tmp_path / "o.obj").exists()


def test_models_build_command(tmp_path, rng):
    side = 6
    gx, gy = np.meshgrid(np.linspace(0, 100, side), np.linspace(0, 100, side))
    mean = np.stack([gx.ravel(), gy.ravel(), np.zeros(side * side)], 1)
    u, _ = np.linalg.qr(rng.normal(size=(3 * side * side, 3)))
    faces = grid_faces(side, side)
    model = PCAModel(mean, u, np.array([9.0, 4.0, 1.0]), faces)
    paths = []
    for i, s in enumerate(model.sample(12, torch.Generator().manual_seed(0))):
        p = tmp_path / f"m{i:02d}.obj"
        write_mesh(Mesh(s, faces), p)
        paths.append(str(p))
    out = tmp_path / "model.npz"
    assert main(["models", "build", *paths, "-o", str(out), "--components", "3",
                 "--no-align"]) == 0
    built = load_model(out)
    assert built.shape.n_components == 3
    # 12 samples of a rank-3 model: the subspace is exact (OBJ stores ~6 significant
    # digits, hence the tolerance).
    proj = built.shape.basis @ (built.shape.basis.T @ u)
    assert np.abs(proj - u).max() < 1e-3
    assert (tmp_path / "models-build.config.json").exists()
    assert main(["models", "build", *paths, "-o", str(tmp_path / "v.npz"),
                 "--variance", "0.5"]) == 0
    assert load_model(tmp_path / "v.npz").shape.n_components < 3


def test_register_command_takes_a_model_and_its_landmarks(tmp_path, capsys):
    from headrecon import LandmarkSet, Model
    from headrecon.io import save_model

    pb = registration_problem(source_subdiv=3, target_subdiv=4, n_landmarks=16)
    src = pb["source"]
    names = [f"p{i}" for i in range(len(pb["source_landmarks"]))]
    lm = LandmarkSet.from_vertex_ids(dict(zip(names, pb["source_landmarks"].tolist(),
                                              strict=True)))
    shape = PCAModel(src.vertices, np.zeros((3 * src.n_vertices, 0)), np.zeros(0), src.faces)
    save_model(Model(shape=shape, landmarks=lm), tmp_path / "template.npz")
    write_mesh(pb["target"], tmp_path / "tgt.obj")
    (tmp_path / "tgt.json").write_text(json.dumps(
        {n: p.tolist() for n, p in zip(names, pb["target_landmarks"], strict=True)}))
    out = tmp_path / "reg.obj"
    assert main(["register", str(tmp_path / "template.npz"), str(tmp_path / "tgt.obj"),
                 "-o", str(out), "--landmarks", "-", str(tmp_path / "tgt.json"),
                 "--stiffness", "50,10,2", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["landmarks"] == len(names)
    err = np.linalg.norm(read_mesh(out).vertices - pb["truth"], axis=1).mean()
    assert err < 0.02 * src.bbox_diagonal
