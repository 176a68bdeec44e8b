"""``headrecon synthetic scans`` and ``headrecon register SCANS --template MODEL``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.cli.main import main
from headrecon.io import read_mesh, save_model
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


def test_register_template_needs_landmarks(scan_set, tmp_path, capsys):
    root, _ = scan_set
    rc = main(["register", str(root / "set" / "scans"), "--template", str(root / "toy.npz"),
               "-o", str(tmp_path / "r")])
    assert rc == 2 and "--landmarks" in capsys.readouterr().err
    rc = main(["register", str(root / "set" / "scans"), "--template", str(root / "toy.npz"),
               "-o", str(tmp_path / "r"), "--landmarks", "-", "lm/{stem}.json",
               "--stiffness-weights", "soft"])
    assert rc == 2 and "--stiffness-weights" in capsys.readouterr().err
