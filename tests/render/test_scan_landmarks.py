"""Automatic 3D landmarks on a scan (headrecon.render.scan_landmarks)."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.camera import Camera
from headrecon.errors import InvalidInputError, NonFiniteError, ShapeMismatchError
from headrecon.landmarks import IBUG68
from headrecon.mesh import Mesh
from headrecon.render.scan_landmarks import (
    ScanLandmarkConfig,
    _rot90_points,
    backproject_depth,
    fuse_observations,
    scan_landmarks,
    sphere_directions,
)


def _icosphere(radius: float = 80.0, subdivisions: int = 3) -> Mesh:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return Mesh(np.asarray(s.vertices), np.asarray(s.faces))


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ----------------------------------------------------------------------------- helpers
def test_sphere_directions_are_unit_and_cover_the_sphere():
    d = sphere_directions(26)
    assert d.shape == (26, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    # every direction of a dense probe set is within 45 degrees of one of the 26
    probe = sphere_directions(2000)
    assert np.degrees(np.arccos((probe @ d.T).max(1).clip(-1, 1))).max() < 45.0
    with pytest.raises(InvalidInputError, match="n: expected"):
        sphere_directions(0)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rot90_points_maps_rotated_pixels_back(k):
    img = np.zeros((9, 9), np.uint8)
    img[2, 6] = 1  # row v = 2, column u = 6
    rot = np.rot90(img, k)
    v, u = np.argwhere(rot == 1)[0]
    np.testing.assert_allclose(_rot90_points(np.array([[u, v]], float), k, 9), [[6, 2]])


def test_backproject_depth_recovers_surface_points(make_renderer):
    """Vertices seen by the camera come back from their projections through the depth
    buffer; tolerance 0.3 mm: bilinear depth between pixel centres vs the true surface of
    an 80 mm sphere's 1,280-triangle approximation at ~0.2 mm per pixel."""
    mesh = _icosphere()
    cam = Camera.look_at((30.0, 20.0, 400.0), (0, 0, 0), focal_px=1000.0, width=320,
                         height=320)
    res = make_renderer(320, 320).render(mesh, cam)
    pts = mesh.vertices[res.visible]
    n = mesh.vertex_normals[res.visible]
    facing = (n * (cam.center - pts)).sum(1) / np.linalg.norm(cam.center - pts, axis=1) > 0.5
    pts = pts[facing]
    back = backproject_depth(cam, res.depth_mm, cam.project(pts).pixels)
    assert np.isfinite(back).all()
    assert np.abs(back - pts).max() < 0.3
    # outside the image, NaN pixels and empty background give NaN
    far = backproject_depth(cam, res.depth_mm, np.array([[-50.0, 3.0], [np.nan, 1.0],
                                                          [2.0, 2.0]]))
    assert np.isnan(far).all()


def test_backproject_takes_the_near_side_of_a_depth_step():
    """At an outline, a point falls on the front surface, not on what lies behind."""
    cam = Camera.look_at((0, 0, 100.0), (0, 0, 0), focal_px=100.0, width=20, height=20)
    depth = np.full((20, 20), 150.0, np.float32)  # the far surface (the neck)
    depth[:, :10] = 100.0  # a near surface on the left half
    p = backproject_depth(cam, depth, np.array([[11.4, 10.0]]))  # 2 px beyond the outline
    assert cam.to_camera_frame(p)[0, 2] == pytest.approx(100.0)
    # a smooth slope is interpolated, not snapped to its nearest part
    slope = np.tile(100.0 + np.arange(20, dtype=np.float32), (20, 1))
    p = backproject_depth(cam, slope, np.array([[11.4, 10.0]]))
    assert cam.to_camera_frame(p)[0, 2] == pytest.approx(111.4)


def test_fuse_observations_rejects_outliers_and_occluded_views():
    rng = np.random.default_rng(0)
    truth = np.array([10.0, -5.0, 30.0])
    obs = truth + 0.5 * rng.standard_normal((9, 3))
    obs[0] += [40.0, 0, 0]  # a gross outlier (another surface)
    obs[1] += [0, 25.0, 0]  # a view in which the point is hidden
    obs[2] = np.nan  # a view without the point
    visible = np.ones(9, bool)
    visible[1] = False
    p, spread, n = fuse_observations(obs, visible, inlier_mm=3.0)
    assert n == 6
    np.testing.assert_allclose(p, obs[3:].mean(0))
    assert np.linalg.norm(p - truth) < 0.6  # 0.5 mm noise over 6 views
    assert 0 < spread < 1.5
    p, spread, n = fuse_observations(np.full((3, 3), np.nan))
    assert n == 0 and np.isnan(p).all()


# ----------------------------------------------------------------------------- input
def test_bad_input_raises_clear_errors():
    m = _icosphere(subdivisions=1)
    v, f = m.vertices, m.faces
    bad = v.copy()
    bad[3, 1] = np.nan
    with pytest.raises(NonFiniteError, match="vertices: expected finite"):
        scan_landmarks(bad, f)
    with pytest.raises(ShapeMismatchError, match="vertices"):
        scan_landmarks(v[:, :2], f)
    with pytest.raises(InvalidInputError, match="faces: expected at least one"):
        scan_landmarks(v, np.zeros((0, 3), np.int64))
    with pytest.raises(InvalidInputError, match="faces"):
        scan_landmarks(v, f + len(v))
    with pytest.raises(ShapeMismatchError, match="colors: expected shape"):
        scan_landmarks(v, f, np.zeros((len(v) - 1, 3), np.uint8))
    with pytest.raises(InvalidInputError, match="colors: expected uint8"):
        scan_landmarks(v, f, np.zeros((len(v), 3)))
    with pytest.raises(InvalidInputError, match="all vertices at one point"):
        scan_landmarks(np.zeros_like(v), f)
    with pytest.raises(InvalidInputError, match="views"):
        ScanLandmarkConfig(views=())
    with pytest.raises(InvalidInputError, match="inlier_mm"):
        ScanLandmarkConfig(inlier_mm=0.0)


# ----------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def synthetic():
    from headrecon.io import resolve_model
    from headrecon.synthetic import default_models

    return default_models(), resolve_model("synthetic-head")


def _skin_head(d, i: int, seed: int):
    from headrecon.render.skin import face_feature_colors, sample_skin_tone, skin_colors
    from headrecon.rng import make_generator

    t = d.template("test")
    mesh = d.test_head_mesh(i, "test")
    c = face_feature_colors(mesh.vertices, t.landmarks,
                            skin_colors(mesh.n_vertices, sample_skin_tone(make_generator(seed))))
    truth = dict(zip(t.landmarks.names, t.landmarks.positions(mesh.vertices), strict=True))
    return mesh, np.rint(255 * c).astype(np.uint8), truth


def _errors(res, truth, names):
    return np.array([np.linalg.norm(res.points[n] - truth[n]) for n in names
                     if n in res.points])


def _needs_gl(make_renderer):
    make_renderer(8, 8)  # skips without offscreen OpenGL (fails in CI)


def test_a_non_face_object_is_not_detected(make_renderer, landmark_cache):
    _needs_gl(make_renderer)
    m = _icosphere()
    v = m.vertices * np.array([1.0, 1.3, 0.9])
    res = scan_landmarks(v, m.faces, config=ScanLandmarkConfig(n_directions=8),
                         cache=landmark_cache)
    assert not res.detected
    # the detector may fire weakly on a bare ellipsoid; the canonical-face fit rejects it
    assert res.reason.startswith("no face")
    assert res.points == {} and res.views == ()


def test_recovers_the_inner_face_of_a_synthetic_head(make_renderer, landmark_cache,
                                                     synthetic):
    """A held-out synthetic head (26,001-vertex test template, not the model's topology)
    in the model frame, three face views, no ears. Tolerances: median 3 mm over iBUG
    18-68 (the benchmark measures ~1.3 mm with the default nine views), every one of them
    within 10 mm; the jaw contour (1-17) is not checked here (benchmark p90 ~20 mm)."""
    _needs_gl(make_renderer)
    d, model = synthetic
    mesh, col, truth = _skin_head(d, 1, 3)
    cfg = ScanLandmarkConfig(n_directions=12, ears=False,
                             views=((0.0, 0.0), (-20.0, 0.0), (20.0, 0.0)))
    res = scan_landmarks(mesh.vertices, mesh.faces, col, model=model, config=cfg,
                         cache=landmark_cache)
    assert res.detected, res.reason
    assert res.convention.startswith("model:synthetic-head")
    assert set(IBUG68) <= set(res.points)
    inner = _errors(res, truth, IBUG68[17:])
    assert np.median(inner) < 3.0
    assert inner.max() < 10.0
    # the face's frame: the model frame's +z forward, +y up
    assert res.frontal @ np.array([0, 0, 1.0]) > np.cos(np.radians(10))
    assert res.up @ np.array([0, 1.0, 0]) > np.cos(np.radians(10))
    assert all(res.n_views[n] >= 1 for n in IBUG68)
    assert res.to_json_dict()["ibug31"] == [float(x) for x in res.points["ibug31"]]


@pytest.mark.slow
def test_random_pose_and_scale_with_ears(make_renderer, landmark_cache, synthetic):
    """The same kind of head rotated uniformly at random (seeded), scaled by 1.1 and
    moved: the default configuration must find it and place the points in the scan's
    frame. Tolerances from benchmarks/scan_landmarks.py (inner iBUG median ~1.3 mm, ears
    ~3 mm): inner median 3 mm, ear median 6 mm, at least 30 of the 40 ear points."""
    _needs_gl(make_renderer)
    d, model = synthetic
    mesh, col, truth = _skin_head(d, 4, 5)
    R = _random_rotation(np.random.default_rng(7))
    t = np.array([120.0, -40.0, 300.0])
    v = 1.1 * mesh.vertices @ R.T + t
    true = {k: 1.1 * R @ p + t for k, p in truth.items()}
    res = scan_landmarks(v, mesh.faces, col, model=model, cache=landmark_cache)
    assert res.detected, res.reason
    assert res.scale > 0
    inner = _errors(res, true, IBUG68[17:])
    assert np.median(inner) < 3.0
    ears = [n for n in res.points if n.startswith("ear_")]
    assert len(ears) >= 30
    assert np.median(_errors(res, true, ears)) < 6.0
    assert res.frontal @ (R @ np.array([0, 0, 1.0])) > np.cos(np.radians(10))
