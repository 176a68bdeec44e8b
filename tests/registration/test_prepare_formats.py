"""The field's formats into ``prepare_model``: a head in a topology never seen, written as
statismo/BFM HDF5, eos ``.bin`` and a FLAME ``.npz`` (with its landmark embedding) with no
landmarks or regions, imported and prepared."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.blendshapes import Blendshapes
from headrecon.io import export_model, import_model
from headrecon.io.landmark_files import read_landmark_definitions
from headrecon.landmarks import IBUG68, LandmarkSet
from headrecon.prepare import PCA_EXPRESSION_BOUNDS, PrepareConfig, prepare_model
from headrecon.registration.nricp import NICPConfig
from headrecon.registration.testing import stand_in_model
from headrecon.registration.transfer import TransferConfig

INNER = [f"ibug{i:02d}" for i in range(18, 69)]
# a shorter schedule than the default (the formats, not the accuracy, are under test;
# test_transfer.py checks the default's)
QUICK = PrepareConfig(ear_points="transfer", transfer=TransferConfig(
    check_axes=False, model_fit_iterations=5, nicp=NICPConfig(
        stiffness=(50.0, 10.0, 2.0), landmark_weights=(0.0,) * 3, max_iterations=5,
        initial_alignment="none")))


@pytest.fixture(scope="module")
def reference():
    from headrecon.synthetic import default_models

    return default_models().head_model


@pytest.fixture(scope="module")
def truth(reference):
    return stand_in_model(reference, seed=5, sample_sigma=1.0, warp_mm=2.0, n_components=12)


def _bare(m):
    return m.replace(landmarks=LandmarkSet.empty(), regions={})


def _check(prepared, truth, tol=2.5):
    m = prepared.model
    e = np.linalg.norm(m.landmarks.subset(INNER).positions(m.shape.mean)
                       - truth.landmarks.subset(INNER).positions(m.shape.mean), axis=1)
    assert e.mean() < tol, e.mean()
    assert {"face", "face_inner", "cranium", "ears", "neck"} <= set(m.regions)


@pytest.mark.parametrize("fmt", ["statismo", "eos"])
def test_statismo_and_eos_files_import_and_prepare(fmt, reference, truth, tmp_path):
    path = export_model(_bare(truth), fmt, tmp_path / f"m.{'h5' if fmt == 'statismo' else 'bin'}")
    model = import_model("statismo" if fmt == "statismo" else "sfm", path)
    np.testing.assert_allclose(model.shape.mean, truth.shape.mean, atol=1e-3)  # eos: float32
    assert len(model.landmarks) == 0
    _check(prepare_model(model, reference, config=QUICK), truth)


def test_flame_npz_with_its_landmark_embedding(reference, truth, tmp_path):
    s = truth.shape
    n = s.n_vertices
    # FLAME layout: metres; shapedirs = scaled identity modes then 4 orthogonal
    # expression modes (PCA: symmetric bounds expected)
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(np.c_[s.basis, rng.normal(size=(3 * n, 4))])
    expr = q[:, -4:] * 3.0
    dirs = np.c_[s.scaled_basis, expr].reshape(n, 3, -1) / 1000.0
    path = tmp_path / "flame.npz"
    np.savez(path, v_template=s.mean / 1000.0, f=s.faces, shapedirs=dirs)
    model = import_model("flame", path, n_shape=s.n_components)
    assert model.expressions is not None and model.expressions.n_expressions == 4
    # FLAME's static embedding: 51 inner iBUG points as faces + barycentric weights
    # here on the truth's nearest vertices (weights 1, 0, 0 in a face holding the vertex)
    v = truth.landmarks.subset(INNER).vertex_ids()
    faces_of = [int(np.flatnonzero((s.faces == i).any(1))[0]) for i in v]
    bary = np.array([[1.0 if s.faces[f][k] == i else 0.0 for k in range(3)]
                     for f, i in zip(faces_of, v, strict=True)])
    emb = tmp_path / "flame_static_embedding.npz"
    np.savez(emb, lmk_face_idx=np.array(faces_of), lmk_b_coords=bary)
    user = read_landmark_definitions(emb, model.template)
    assert user.names == IBUG68[17:]
    prepared = prepare_model(model, reference, landmarks=user, config=QUICK)
    assert prepared.report["landmarks"]["ibug"] == {"user": 51, "transferred": 17}
    assert prepared.report["expression_bounds"] == list(PCA_EXPRESSION_BOUNDS)
    assert prepared.model.info.extra["expression_bounds"] == list(PCA_EXPRESSION_BOUNDS)
    m = prepared.model
    np.testing.assert_allclose(m.landmarks.subset(INNER).positions(m.shape.mean),
                               user.positions(m.shape.mean), atol=1e-9)  # the user's win
    _check(prepared, truth)
    assert isinstance(m.expressions, Blendshapes)
