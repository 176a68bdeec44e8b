"""Lifting and mirroring on a procedural stand-in head with known ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.camera import Camera, axis_angle_to_matrix
from headrecon.ears import (
    EarConfig,
    EarLandmarks2D,
    NoVisibleEarError,
    detect_ear_landmarks,
    ear_names,
    lift_ear_landmarks,
    points_visible,
    sagittal_mirror,
)
from headrecon.ears.geometry import IBUG68_MIRROR, cast_rays
from headrecon.errors import FileFormatError, HeadreconError

from ._standin import standin_model

NAMES = (ear_names("left"), ear_names("right"))


@pytest.fixture(scope="module")
def model():
    return standin_model()


def _ears(model, verts):
    return np.stack([model.landmarks.subset(n).positions(verts) for n in NAMES])


def _exact_detections(model, verts_true, verts_fit, cam, min_visible=6):
    """2D 'detections' = exact projections of the true ear landmarks; visibility from
    the fitted mesh (as detect_ear_landmarks computes it)."""
    e_true, e_fit = _ears(model, verts_true), _ears(model, verts_fit)
    vis = np.stack([points_visible(e, cam, verts_fit, model.shape.faces) for e in e_fit])
    det = vis.sum(1) >= min_visible
    pts = np.stack([cam.project(e).pixels for e in e_true])
    pts[~det] = np.nan
    init = np.stack([cam.project(e).pixels for e in e_fit])
    counts = vis.sum(1)
    side = None if not det.any() else ("left" if counts[0] > counts[1] else "right")
    return EarLandmarks2D(NAMES, pts, init, vis, det, (None, None), side, 0.0)


def test_cast_rays_hits_a_triangle_at_the_known_distance():
    v = np.array([[0.0, 0, 10], [1, 0, 10], [0, 1, 10]])
    f = np.array([[0, 1, 2]])
    t, face = cast_rays(np.zeros(3), np.array([[0.02, 0.03, 1.0], [0.2, 0.2, 1.0]]), v, f)
    assert t[0] == pytest.approx(10.0, rel=1e-12)  # origin + t · direction reaches z = 10
    assert face.tolist() == [0, -1] and np.isinf(t[1])


@pytest.mark.parametrize("yaw", [-60.0, -35.0, 35.0, 60.0])
def test_lifting_exact_points_recovers_the_ear(model, yaw):
    v = model.shape.mean
    cam = Camera.orbit(yaw, 5.0, 700.0, focal_px=1400.0)
    d = _exact_detections(model, v, v, cam)
    side = "right" if yaw > 0 else "left"
    assert d.visible_ear == side  # positive yaw shows the subject's right ear
    res = lift_ear_landmarks(d, cam, model, vertices=v)
    truth = _ears(model, v)
    k = ("left", "right").index(side)
    # exact 2D points on the exact mesh: PnP returns the fitted camera (no correction),
    # back-projection hits the landmark vertices; 0.5 mm bounds float round-off with room
    assert np.abs(res.points[k] - truth[k]).max() <= 0.5
    vis = d.visible[k]
    assert np.nanmax(np.linalg.norm(res.backprojected[k, vis] - truth[k, vis], axis=1)) <= 0.5
    # the fitted ear already explains the detections (misfit 0 < min_misfit_px): kept
    assert not res.correction_ok[k] and res.reprojection_rmse_px[k] < 1e-3
    # forcing the PnP step: it returns the fitted camera, so the ear does not move
    forced = lift_ear_landmarks(d, cam, model, vertices=v, config=EarConfig(min_misfit_px=0))
    assert forced.correction_ok[k]
    assert np.abs(forced.points[k] - truth[k]).max() <= 0.5
    # the other ear is mirrored; the stand-in is exactly symmetric, so the mirror is
    # exact up to round-off (bound 1 mm as the brief asks)
    assert res.mirrored[1 - k] and not res.mirrored[k]
    assert np.linalg.norm(res.points[1 - k] - truth[1 - k], axis=1).max() <= 1.0
    assert res.mirror.residual_mm < 1e-6


def test_pnp_correction_recovers_a_rigidly_moved_ear(model):
    """The true ear is the fitted ear turned 6° and shifted 2.5 mm: lifting with exact
    2D points of the true ear puts the lifted ear on it."""
    v_fit = model.shape.mean
    ear_ids = np.unique(model.landmarks.subset(NAMES[1]).triangles)
    c = v_fit[ear_ids].mean(0)
    R = np.asarray(axis_angle_to_matrix(np.radians([3.0, -4.0, 3.5])))
    v_true = v_fit.copy()
    v_true[ear_ids] = (v_fit[ear_ids] - c) @ R.T + c + np.array([1.5, -2.0, 0.5])
    cam = Camera.orbit(55.0, 0.0, 700.0, focal_px=1400.0)
    d = _exact_detections(model, v_true, v_fit, cam)
    res = lift_ear_landmarks(d, cam, model, vertices=v_fit)
    truth = _ears(model, v_true)[1]
    before = np.linalg.norm(res.fitted[1] - truth, axis=1).max()
    after = np.linalg.norm(res.points[1] - truth, axis=1).max()
    assert before > 3.0
    # exact correspondences of a rigid motion: PnP recovers it up to solver tolerance
    assert after <= 0.5
    assert res.correction_ok[1]


def test_depth_lift_puts_visible_points_on_their_rays(model):
    """PnP switched off: the fitted ear is 3 mm off; the depth lift moves every visible
    point onto the ray of its (exact) detection, at the fitted depth, so the lifted ear
    reprojects onto the detections and lies closer to the truth; 'rigid' keeps it."""
    v_fit = model.shape.mean
    ear_ids = np.unique(model.landmarks.subset(NAMES[1]).triangles)
    v_true = v_fit.copy()
    v_true[ear_ids] += np.array([0.0, 2.5, -1.5])
    cam = Camera.orbit(50.0, 0.0, 700.0, focal_px=1400.0)
    d = _exact_detections(model, v_true, v_fit, cam)
    off = EarConfig(min_misfit_px=1e9)
    res = lift_ear_landmarks(d, cam, model, vertices=v_fit, config=off)
    vis = d.visible[1]
    assert np.abs(cam.project(res.points[1, vis]).pixels - d.points[1, vis]).max() < 1e-6
    truth = _ears(model, v_true)[1]
    before = np.linalg.norm(res.fitted[1] - truth, axis=1).mean()
    after = np.linalg.norm(res.points[1] - truth, axis=1).mean()
    assert before > 2.5 and after < 0.6 * before
    rigid = lift_ear_landmarks(d, cam, model, vertices=v_fit,
                               config=EarConfig(min_misfit_px=1e9, lift="rigid"))
    np.testing.assert_allclose(rigid.points[1], rigid.fitted[1])


def test_sagittal_mirror_of_a_tilted_symmetric_head_is_its_plane(model):
    v = model.shape.mean
    R = np.asarray(axis_angle_to_matrix(np.array([0.1, 0.3, -0.2])))
    t = np.array([5.0, -3.0, 40.0])
    vt = v @ R.T + t
    pts = model.landmarks.subset(
        [f"ibug{i:02d}" for i in range(1, 69)]).positions(vt)
    m = sagittal_mirror(pts, np.asarray(IBUG68_MIRROR))
    # the plane x = 0 of the head, moved by (R, t)
    assert abs(abs(m.normal @ R[:, 0]) - 1) < 1e-9
    assert abs(m.normal @ t - m.offset) < 1e-6
    left = model.landmarks.subset(NAMES[0]).positions(vt)
    right = model.landmarks.subset(NAMES[1]).positions(vt)
    assert np.abs(m.apply(left) - right).max() <= 1e-6


def test_no_visible_ear_is_a_typed_result_then_an_error(model):
    v = model.shape.mean
    # a tight frontal view of the face: both ears (|x| > 75 mm) fall outside the image
    cam = Camera.orbit(0.0, 0.0, 700.0, focal_px=3000.0, width=320, height=240)
    img = np.zeros((240, 320, 3), np.uint8)
    det = detect_ear_landmarks(img, cam, model, vertices=v, landmarker=object())
    assert det.visible_ear is None and not det.detected.any()
    with pytest.raises(NoVisibleEarError):
        lift_ear_landmarks(det, cam, model, vertices=v)


def test_bad_inputs_name_the_problem(model):
    v = model.shape.mean
    cam = Camera.orbit(40.0, 0.0, 700.0, focal_px=1400.0)
    with pytest.raises(HeadreconError, match="vertices"):
        detect_ear_landmarks(np.zeros((480, 640, 3), np.uint8), cam, model, vertices=v[:-1])
    with pytest.raises(HeadreconError, match="image"):
        detect_ear_landmarks(np.zeros((10, 10, 3), np.uint8), cam, model, vertices=v)


def test_fit_json_missing_fields(tmp_path, model):
    from headrecon.cli.ears import read_fit_json
    from headrecon.io import save_model

    mpath = tmp_path / "m.npz"
    save_model(model, mpath)
    cam = Camera.orbit(40.0, 0.0, 700.0, focal_px=1400.0)
    cases = {
        "no camera": {"model": str(mpath), "vertices": model.shape.mean.tolist()},
        "no shape": {"model": str(mpath), "camera": cam.to_dict()},
        "no model": {"camera": cam.to_dict(), "vertices": model.shape.mean.tolist()},
        "bad camera": {"model": str(mpath), "camera": {"K": [[1]]},
                       "vertices": model.shape.mean.tolist()},
        "wrong size": {"model": str(mpath), "camera": cam.to_dict(), "vertices": [[0, 0, 0]]},
    }
    for what, doc in cases.items():
        p = tmp_path / f"{what}.json"
        p.write_text(json.dumps(doc))
        with pytest.raises(FileFormatError):
            read_fit_json(p)
    ok = tmp_path / "ok.json"
    ok.write_text(json.dumps({"model": str(mpath), "camera": cam.to_dict(),
                              "identity": [0.5, -0.5]}))
    c2, v2, m2 = read_fit_json(ok)
    assert np.allclose(v2, model.shape.instance(np.array([0.5, -0.5])))
    assert np.allclose(c2.K, cam.K)
