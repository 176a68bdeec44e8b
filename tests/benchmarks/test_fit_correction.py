"""Fit corrections (benchmarks/experiments/fit_correction.py, an experiment not adopted):
a known bias of the fit is learned and undone, corrected fits stay consistent, files
round-trip and bad ones are refused."""

import numpy as np
import pytest
import torch

from benchmarks.experiments.fit_correction import (
    CorrectionData,
    head_angles,
    learn_correction,
    load_correction,
    save_correction,
)
from headrecon.camera import Camera, axis_angle_to_matrix, matrix_to_axis_angle
from tests.fitting._face import face_model

W, H, F = 640, 480, 900.0


def _biased_fits(n: int, rng, K: int = 6, E: int = 3):
    """Fits with a known linear bias: identity shrunk to 0.6 of the truth plus a constant
    offset, expressions exact, and a pitch error of 2 degrees per unit of the first
    identity coefficient (the pitch-shape trade of a real fit), with small noise."""
    ident = rng.standard_normal((n, K))
    expr = rng.uniform(0, 1, (n, E))
    yaw = rng.uniform(-0.4, 0.4, n)
    R_true = np.stack([Camera.orbit(np.degrees(y), 0.0, 600.0, (0, 0, 0), F, W, H).R
                       for y in yaw])
    fit_ident = 0.6 * ident + 0.2 + 0.02 * rng.standard_normal((n, K))
    pitch = np.radians(2.0) * ident[:, 0] + np.radians(0.05) * rng.standard_normal(n)
    eps = np.zeros((n, 3))
    eps[:, 0] = pitch
    R_fit = np.einsum("nij,njk->nik", axis_angle_to_matrix(torch.as_tensor(eps)).numpy(),
                      R_true)
    return CorrectionData(fit_ident, expr, R_fit, ident, expr, R_true)


def test_head_angles_read_the_orbit_yaw_and_pitch():
    for yaw, pitch, tol in ((0.0, 0.0, 1e-9), (20.0, 0.0, 1e-9), (0.0, -8.0, 1e-9),
                            (-15.0, 8.0, 0.5)):
        R = Camera.orbit(yaw, pitch, 600.0, (0, 0, 0), F, W, H).R
        np.testing.assert_allclose(np.degrees(head_angles(R[None])[0]), [yaw, pitch],
                                   atol=tol)


def test_a_known_bias_is_learned_and_undone(rng):
    data = _biased_fits(400, rng)
    corr = learn_correction(data, model_digest="d", fit_key="k",
                            expression_names=("a", "b", "c"))
    before_c, after_c = corr.heldout["coefficients"]
    before_p, after_p = corr.heldout["pose_deg"]
    assert after_c < 0.1 * before_c           # 0.6-shrink + offset, almost noise-free
    assert before_p > 1.0 and after_p < 0.25  # 2 deg per sd of identity[0]
    new = _biased_fits(50, rng)
    ident, expr, R = corr.predict(new.identity, new.expression, new.rotation)
    np.testing.assert_allclose(ident, new.true_identity, atol=0.15)
    np.testing.assert_allclose(expr, new.true_expression, atol=0.05)
    err = np.degrees(np.linalg.norm(matrix_to_axis_angle(torch.as_tensor(
        np.einsum("nij,nkj->nik", R, new.true_rotation))).numpy(), axis=1))
    assert err.mean() < 0.25


def test_a_corrected_fit_is_consistent(rng):
    """apply(): vertices re-evaluated from the corrected coefficients, rotation the
    predicted one, the face centroid where the fit put it in the camera frame, the focal
    kept, expressions within the fit's bounds."""
    from headrecon.fitting import FitConfig, FitTarget, fit, model_landmarks_2d
    from headrecon.landmarks import IBUG68

    model = face_model(rows=24, cols=28, n_identity=5)
    E = len(model.expression_names)
    cam = Camera.orbit(10.0, 3.0, 650.0, (0.0, 0.0, 30.0), F, W, H)
    verts = model.instance(rng.standard_normal(5), np.full(E, 0.3))
    y = model_landmarks_2d(model, verts, cam, IBUG68)
    res = fit(model, FitTarget(y, size=(W, H)), config=FitConfig(focal_px=F),
              dtype=torch.float64)
    data = _biased_fits(60, rng, K=5, E=E)
    corr = learn_correction(data, model_digest=model.digest(), fit_key="k",
                            expression_names=tuple(model.expression_names))
    out = corr.apply(res, model)
    ident, expr, R = corr.predict(res.identity, res.expression,
                                  np.stack([c.R for c in res.cameras]))
    np.testing.assert_allclose(out.identity, ident)
    np.testing.assert_allclose(out.expression, np.clip(expr, 0, 1))
    np.testing.assert_allclose(out.cameras[0].R, R[0], atol=1e-12)
    np.testing.assert_allclose(out.vertices[0], model.instance(out.identity[0],
                                                               out.expression[0]), atol=1e-9)
    c_old = res.cameras[0].R @ res.vertices[0].mean(0) + res.cameras[0].t
    c_new = out.cameras[0].R @ out.vertices[0].mean(0) + out.cameras[0].t
    np.testing.assert_allclose(c_new, c_old, atol=1e-9)
    np.testing.assert_array_equal(out.cameras[0].K, res.cameras[0].K)
    np.testing.assert_allclose(axis_angle_to_matrix(torch.as_tensor(
        out.state.axis_angle)).numpy()[0], R[0], atol=1e-9)


def test_files_round_trip_and_bad_ones_are_refused(rng, tmp_path):
    from headrecon.errors import FileFormatError, InvalidInputError

    corr = learn_correction(_biased_fits(40, rng), model_digest="abc", fit_key="m+fit-1",
                            expression_names=("a", "b", "c"))
    path = save_correction(corr, tmp_path / "c.npz")
    back = load_correction(path)
    np.testing.assert_array_equal(back.coefficients, corr.coefficients)
    np.testing.assert_array_equal(back.rotation, corr.rotation)
    assert (back.fit_key, back.expression_names, back.ridges) == \
        (corr.fit_key, corr.expression_names, corr.ridges)
    assert back.heldout["pose_deg"] == pytest.approx(corr.heldout["pose_deg"])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match="bad.npz"):
        load_correction(bad)
    with pytest.raises(InvalidInputError, match="identity modes"):
        back.check(face_model(rows=8, cols=8, n_identity=2), "m+fit-1")
    with pytest.raises(InvalidInputError, match="at least"):
        learn_correction(_biased_fits(5, rng), model_digest="a", fit_key="k",
                         expression_names=("a", "b", "c"))


def test_a_correction_is_learned_once_into_the_store_and_found_by_source_id(rng, tmp_path):
    """Keyed by the model's declared source id, the fits' key and the renders; learned
    on first use, then read; another number of renders is another artifact."""
    from types import SimpleNamespace

    from benchmarks.experiments.fit_correction import build_correction, find_correction

    corr = learn_correction(_biased_fits(40, rng), model_digest="abc", fit_key="m+fit-1",
                            expression_names=("a", "b", "c"))
    model = SimpleNamespace(info=SimpleNamespace(source_id="test@1:stub", name="stub"),
                            shape=SimpleNamespace(n_components=corr.n_identity),
                            expression_names=("a", "b", "c"))
    calls = []

    def learn():
        calls.append(1)
        return corr

    assert find_correction(model, "m+fit-1", tmp_path, settings={"n_renders": 40}) is None
    a = build_correction(model, "m+fit-1", learn, tmp_path, settings={"n_renders": 40})
    b = build_correction(model, "m+fit-1", learn, tmp_path, settings={"n_renders": 40})
    assert len(calls) == 1
    np.testing.assert_array_equal(a.coefficients, b.coefficients)
    got = find_correction(model, "m+fit-1", tmp_path, settings={"n_renders": 40})
    np.testing.assert_array_equal(got.rotation, corr.rotation)
    assert find_correction(model, "m+fit-1", tmp_path, settings={"n_renders": 80}) is None
