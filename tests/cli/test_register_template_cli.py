"""``headrecon synthetic scans`` and ``headrecon register SCANS --template MODEL``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import read_mesh, save_model, write_mesh
from headrecon.runner import MANIFEST, read_manifest
from headrecon.synthetic import toy_model


@pytest.fixture(scope="module")
def scan_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("scans")
    model = toy_model(n_individuals=30, n_components=8, seed=0)
    save_model(model, root / "toy.npz")
    assert main(["synthetic", "scans", "-o", str(root / "set"), "--n", "2", "--model",
                 str(root / "toy.npz"), "--seed", "3", "--pixel-mm", "4"]) == 0
    return root, model


def test_scan_set_keeps_the_truth_apart(scan_set):
    root, model = scan_set
    index = json.loads((root / "set" / "truth" / "index.json").read_text())["scans"]
    assert [r["name"] for r in index] == ["scan_0000", "scan_0001"]
    for r in index:
        scan = read_mesh(root / "set" / "scans" / f"{r['name']}.ply")
        assert scan.colors is not None and scan.n_vertices != model.n_vertices
        tr = np.load(root / "set" / "truth" / f"{r['name']}.npz")
        assert tr["vertices"].shape == (model.n_vertices, 3) and tr["observed"].any()
        lm = json.loads((root / "set" / "truth" / f"{r['name']}.landmarks.json").read_text())
        assert set(lm) == set(model.landmarks.names)
    assert not list((root / "set" / "scans").glob("*.json"))  # nothing beside the scans


def test_register_template_batch(scan_set, tmp_path):
    root, model = scan_set
    out = tmp_path / "reg"
    argv = ["register", str(root / "set" / "scans"), "--template", str(root / "toy.npz"),
            "-o", str(out), "--landmarks", "-",
            str(root / "set" / "truth" / "{stem}.landmarks.json"),
            "--stiffness-weights", "face", "--sheet", "1"]
    assert main(argv) == 0
    recs = read_manifest(out / MANIFEST)
    assert len(recs) == 2 and all(r["status"] == "ok" for r in recs)
    for r in recs:
        s = r["summary"]
        assert s["status"] in ("ok", "failed") and "residual_mm" in s["statistics"]
        reg = read_mesh(s["output"])
        np.testing.assert_array_equal(reg.faces, model.faces)
        stem = r["input"].rsplit("/", 1)[-1][:-4]
        tr = np.load(root / "set" / "truth" / f"{stem}.npz")
        err = np.linalg.norm(reg.vertices - tr["vertices"], axis=1) / float(tr["scale"])
        # tolerance: the 8-component toy model on a new head, exact landmarks, 4 mm scan
        assert err[tr["observed"]].mean() < 4.0
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["scans"]) == 2 and (out / "report.md").exists()
    # the old form still needs a target
    assert main(["register", str(root / "toy.npz"), "-o", str(tmp_path / "x.ply")]) == 2


def test_register_template_rejects_bad_options(scan_set, tmp_path, capsys):
    root, _ = scan_set
    rc = main(["register", str(root / "set" / "scans"), "--template", str(root / "toy.npz"),
               "-o", str(tmp_path / "r"), "--landmarks", "model.json", "lm/{stem}.json"])
    assert rc == 2 and "--landmarks" in capsys.readouterr().err
    rc = main(["register", str(root / "set" / "scans"), "--template", str(root / "toy.npz"),
               "-o", str(tmp_path / "r"), "--landmarks", "-", "lm/{stem}.json",
               "--stiffness-weights", "soft"])
    assert rc == 2 and "--stiffness-weights" in capsys.readouterr().err


def _gl_or_skip():
    from headrecon.errors import DependencyError
    from headrecon.render import Renderer

    from ..conftest import unavailable

    try:
        Renderer(8, 8).close()
    except DependencyError as exc:
        unavailable(f"no offscreen OpenGL: {exc}")


def test_register_template_without_landmarks_rejects_a_scan_without_a_face(
        scan_set, tmp_path, landmark_cache):
    """No --landmarks: register looks for the landmarks itself; a box has no face, so
    it is reported failed with the landmarker's reason and no registration is written."""
    import trimesh

    from headrecon.mesh import Mesh

    _gl_or_skip()
    root, _ = scan_set
    s = trimesh.creation.box(extents=(120.0, 160.0, 90.0))
    (tmp_path / "scans").mkdir()
    write_mesh(Mesh(np.asarray(s.vertices), np.asarray(s.faces)), tmp_path / "scans" / "box.ply")
    out = tmp_path / "reg"
    rc = main(["register", str(tmp_path / "scans"), "--template", str(root / "toy.npz"),
               "-o", str(out), "--sheet", "0", "--cache-dir", str(landmark_cache)])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    (row,) = rep["scans"]
    assert row["status"] == "failed" and row["output"] is None
    assert row["failure_reasons"][0].startswith("no landmarks: no face")
    assert not list(out.rglob("landmarks.json")) and not list(out.rglob("registered.*"))


@pytest.mark.slow
def test_register_template_finds_the_landmarks_itself(tmp_path, landmark_cache):
    """A synthetic raw scan of a population head (another topology, noise, holes, random
    pose): without --landmarks the automatic landmarks (written beside the registration)
    are near the truth and the registration is close to the true correspondence.
    Tolerances (docs/scans.md, benchmarks/raw_scans.py on 6 such scans): the inner iBUG
    median was 2.1 mm (4 mm: one scan, not six); the error over the observed vertices
    0.2-1.2 mm per scan (3 mm: one scan may be worse, a wrong fit is ~8 mm)."""
    _gl_or_skip()
    sets = tmp_path / "set"
    assert main(["synthetic", "scans", "-o", str(sets), "--n", "1", "--seed", "5"]) == 0
    out = tmp_path / "reg"
    rc = main(["register", str(sets / "scans"), "--template", "synthetic-head", "-o", str(out),
               "--sheet", "0", "--cache-dir", str(landmark_cache)])
    assert rc == 0
    (row,) = json.loads((out / "report.json").read_text())["scans"]
    assert row["output"] is not None, row["failure_reasons"]
    found = json.loads((next(out.rglob("landmarks.json"))).read_text())
    truth = json.loads((sets / "truth" / "scan_0000.landmarks.json").read_text())
    inner = [np.linalg.norm(np.subtract(found[f"ibug{i:02d}"], truth[f"ibug{i:02d}"]))
             for i in range(18, 69) if f"ibug{i:02d}" in found]
    assert len(inner) > 40 and np.median(inner) < 4.0
    tr = np.load(sets / "truth" / "scan_0000.npz")
    reg = read_mesh(row["output"]).vertices
    err = np.linalg.norm(reg - tr["vertices"], axis=1) / float(tr["scale"])
    assert err[tr["observed"]].mean() < 3.0
