"""``headrecon models import ... --prepare`` / ``models prepare`` on a head model in the
LYHM layout and a face model in the LSFM layout, in topologies never seen and with no
landmarks or regions, then ``combine --method gp`` on the two and the checks of ``fit``
and ``reconstruct``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.io

from headrecon.cli.main import main
from headrecon.io import load_model
from headrecon.landmarks import IBUG68
from headrecon.registration.testing import stand_in_model

INNER = [f"ibug{i:02d}" for i in range(18, 69)]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """head.mat (LYHM), face.mat (LSFM) and the truth models beside them."""
    from headrecon.synthetic import default_models

    d = tmp_path_factory.mktemp("prepare-cli")
    ref = default_models().head_model
    head = stand_in_model(ref, seed=2, sample_sigma=1.0, warp_mm=2.0, n_components=30)
    face = stand_in_model(default_models().face_model, seed=4, sample_sigma=1.0,
                          n_components=30)
    s = head.shape
    scipy.io.savemat(d / "head.mat", {"shp": {"mu": s.mean.reshape(-1), "eigVec": s.basis,
                                              "eigVal": s.variances}, "faces": s.faces + 1})
    s = face.shape
    scipy.io.savemat(d / "face.mat", {"mean": s.mean.reshape(-1), "components": s.basis.T,
                                      "eigenvalues": s.variances, "trilist": s.faces})
    return d, head, face


def _err(model, truth, names):
    m = model.shape.mean
    return np.linalg.norm(model.landmarks.subset(names).positions(m)
                          - truth.landmarks.subset(names).positions(m), axis=1)


@pytest.mark.slow  # ~3 min on 2 cores: two prepares (renders + NICP) and a GP combine
def test_import_prepare_combine(files, tmp_path, capsys):
    d, head_truth, face_truth = files
    head = tmp_path / "head.npz"
    assert main(["models", "import", "lyhm", str(d / "head.mat"), "-o", str(head),
                 "--prepare", "--reference", "synthetic-head", "--ear-points", "transfer"]) == 0
    text = capsys.readouterr().out
    assert "prepared" in text and "head model" in text
    assert (tmp_path / "head.prepare.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "head.prepare.json").read_text())["kind"] == "head"
    h = load_model(head)
    assert _err(h, head_truth, INNER).mean() < 2.5
    from headrecon.reconstruct import check_reconstruct_model

    check_reconstruct_model(h)   # what `headrecon reconstruct --model` needs

    # the face model: imported bare, prepared with the user's own nose tip as a .pts
    # of all 68 (they win by name): here the truth itself
    face_raw = tmp_path / "face-raw.npz"
    assert main(["models", "import", "lsfm", str(d / "face.mat"), "-o", str(face_raw)]) == 0
    pts = tmp_path / "mine.pts"
    p = face_truth.landmarks.subset(IBUG68).positions(face_truth.shape.mean)
    pts.write_text("version: 1\nn_points: 68\n{\n" + "\n".join(" ".join(f"{x:.6f}" for x in r)
                                                           for r in p) + "\n}\n")
    face = tmp_path / "face.npz"
    capsys.readouterr()
    assert main(["models", "prepare", str(face_raw), "-o", str(face), "--landmarks", str(pts),
                 "--reference", "synthetic-head", "--no-sheet", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["kind"] == "face" and report["landmarks"]["ibug"] == {"user": 68}
    f = load_model(face)
    assert _err(f, face_truth, IBUG68).max() < 1e-3
    assert set(f.regions) == {"face", "face_inner"}

    # the two combine (GP method: aligned on their shared iBUG landmarks)
    out = tmp_path / "combined.npz"
    assert main(["combine", "--method", "gp", "--head", str(head), "--face", str(face),
                 "-o", str(out), "--json"]) == 0
    combined = load_model(out)
    assert combined.n_vertices == h.n_vertices
