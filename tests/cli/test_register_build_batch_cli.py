"""``register`` over a folder of targets and ``models build`` from a folder of meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import load_model, read_mesh, write_mesh
from headrecon.registration.testing import registration_problem
from headrecon.runner import MANIFEST, read_manifest


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    root = tmp_path_factory.mktemp("reg-batch")
    pb = registration_problem(source_subdiv=2, target_subdiv=3, n_landmarks=12)
    write_mesh(pb["source"], root / "src.ply")
    names = [f"p{i}" for i in range(len(pb["source_landmarks"]))]
    (root / "src.json").write_text(json.dumps(
        {n: int(i) for n, i in zip(names, pb["source_landmarks"], strict=True)}))
    targets = root / "targets"
    lms = root / "lm"
    targets.mkdir()
    lms.mkdir()
    for k, shift in enumerate((0.0, 5.0)):
        write_mesh(pb["target"].with_vertices(pb["target"].vertices + shift),
                   targets / f"t{k}.ply")
        (lms / f"t{k}.json").write_text(json.dumps(
            {n: (p + shift).tolist() for n, p in zip(names, pb["target_landmarks"],
                                                      strict=True)}))
    (targets / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    return root, pb


def test_register_folder_one_output_per_target(problem, tmp_path):
    root, pb = problem
    out = tmp_path / "out"
    argv = ["register", str(root / "src.ply"), str(root / "targets"), "-o", str(out),
            "--landmarks", str(root / "src.json"), str(root / "lm" / "{stem}.json"),
            "--stiffness", "50,10,2"]
    assert main(argv) == 1  # broken.ply failed
    recs = {r["input"].split("/")[-1]: r for r in read_manifest(out / MANIFEST)}
    assert recs["broken.ply"]["status"] == "failed" and "broken.ply" in recs["broken.ply"][
        "error"]
    for k, shift in enumerate((0.0, 5.0)):
        reg = read_mesh(out / f"t{k}" / "registered.ply")
        np.testing.assert_array_equal(reg.faces, pb["source"].faces)
        err = np.linalg.norm(reg.vertices - (pb["truth"] + shift), axis=1).mean()
        assert err < 0.03 * pb["source"].bbox_diagonal, err
        assert recs[f"t{k}.ply"]["summary"]["output"] == str(out / f"t{k}" / "registered.ply")
    # the rerun skips the finished targets; a changed template is a new key
    assert main(argv) == 1
    assert [r["status"] for r in read_manifest(out / MANIFEST)[3:]].count("skipped") == 2
    write_mesh(pb["source"].with_vertices(pb["source"].vertices * 1.01), root / "src.ply")
    assert main(argv) == 1
    assert [r["status"] for r in read_manifest(out / MANIFEST)[6:]].count("ok") == 2
    write_mesh(pb["source"], root / "src.ply")


def test_models_build_from_a_folder_names_a_bad_mesh(problem, tmp_path, capsys):
    root, pb = problem
    good = tmp_path / "meshes"
    good.mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):
        write_mesh(pb["source"].with_vertices(pb["source"].vertices
                                              + rng.normal(0, 1, pb["source"].vertices.shape)),
                   good / f"m{i}.ply")
    assert main(["models", "build", str(good), "-o", str(tmp_path / "m.npz"),
                 "--components", "3", "--no-align"]) == 0
    assert load_model(tmp_path / "m.npz").shape.n_components == 3
    (good / "zz.ply").write_text("not a mesh")
    rc = main(["models", "build", str(good / "*.ply"), "-o", str(tmp_path / "n.npz")])
    assert rc == 2 and "zz.ply" in capsys.readouterr().err
