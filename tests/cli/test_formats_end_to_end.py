"""The field's formats end to end (issue 32, item 4): a head model in a topology never seen,
written as statismo/BFM ``.h5``, eos ``.bin`` and a FLAME ``.pkl`` with PCA expressions,
each with no landmarks or regions, goes through ``models import --prepare`` (which builds
its refined dense map and regressor), then ``headrecon fit`` and ``headrecon reconstruct``
on a render, as a user runs them. (LYHM and LSFM ``.mat`` through ``combine``:
test_models_prepare_cli.py.)"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from headrecon.cli.main import main

IMAGE = "assets/example_synthetic.png"


@pytest.fixture(scope="module")
def stand_in():
    """A remeshed, shuffled synthetic head with a new mean and 4 orthogonal expression
    modes (a PCA expression space, as FLAME's)."""
    from headrecon.io import resolve_model
    from headrecon.landmarks import LandmarkSet
    from headrecon.registration.testing import stand_in_model

    head = stand_in_model(resolve_model("synthetic-head"), seed=2, sample_sigma=1.0,
                          warp_mm=2.0, n_components=16)
    return head.replace(landmarks=LandmarkSet.empty(), regions={})


def _write(fmt: str, model, folder):
    from headrecon.io import export_model

    if fmt == "statismo":
        return "statismo", export_model(model, "statismo", folder / "bfm.h5"), []
    if fmt == "eos":
        return "sfm", export_model(model, "eos", folder / "sfm.bin"), []
    s = model.shape
    n = s.n_vertices
    q, _ = np.linalg.qr(np.c_[s.basis, np.random.default_rng(0).normal(size=(3 * n, 4))])
    dirs = np.c_[s.scaled_basis, q[:, -4:] * 3.0].reshape(n, 3, -1) / 1000.0  # metres
    path = folder / "generic_model.pkl"
    with open(path, "wb") as fh:  # a release's layout, Python-2 protocol
        pickle.dump({"v_template": s.mean / 1000.0, "f": s.faces.astype(np.uint32),
                     "shapedirs": dirs, "bs_style": "lbs"}, fh, protocol=2)
    return "flame", path, ["--n-shape", str(s.n_components)]


@pytest.mark.slow  # about 1 min a format on 2 cores: a prepare, 20 renders, a fit, a head
@pytest.mark.parametrize("fmt", ["statismo", "eos", "flame"])
def test_import_prepare_fit_reconstruct(fmt, stand_in, landmark_cache, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "landmarks").symlink_to(landmark_cache / "landmarks")
    name, path, extra = _write(fmt, stand_in, tmp_path)
    model = tmp_path / "mine.npz"
    flags = ["--cache-dir", str(cache)]
    assert main(["models", "import", name, str(path), "-o", str(model), *extra, "--prepare",
                 "--reference", "synthetic-head", "--no-sheet", "--dense-renders", "20",
                 "--json", *flags]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["artifacts"]) == {"dense_map", "regressor"}

    # fit: the prepared model's refined map, its declared expression bounds
    assert main(["fit", IMAGE, "--model", str(model), "-o", str(tmp_path / "fit"),
                 "--landmarker", "mesh", *flags]) == 0
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["dense_map"] == "refined"
    assert [a["kind"] for a in fit["artifacts"]] == ["dense-map"]
    bounds = fit["config"]["expression_bounds"]
    assert bounds == ([-3.0, 3.0] if fmt == "flame" else [0.0, 1.0])

    # reconstruct: the artifacts prepare built, nothing built now; uncalibrated, said so
    rec = tmp_path / "rec"
    assert main(["reconstruct", IMAGE, "--model", str(model), "-o", str(rec),
                 "--uncalibrated", *flags]) == 0
    params = json.loads((rec / "parameters.json").read_text())
    assert params["uncertainty"] == "uncalibrated" and params["dense_map"] == "refined"
    used = {a["kind"]: a["key"] for a in params["artifacts"]}
    assert used == {"dense-map": report["artifacts"]["dense_map"]["artifact"]["key"],
                    "regressor": report["artifacts"]["regressor"]["artifact"]["key"]}
    from headrecon.io import load_model
    from headrecon.io.mesh_io import read_mesh

    head = read_mesh(rec / "head.ply")
    m = load_model(model)
    assert head.vertices.shape == (m.n_vertices, 3) and np.isfinite(head.vertices).all()
    # the head is near the model's population (a bounded fit, not a blow-up)
    assert np.sqrt(((head.vertices - m.shape.mean) ** 2).sum(1)).mean() < 15.0
