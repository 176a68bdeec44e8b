"""Dense correspondence maps (headrecon.fitting.dense)."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.errors import (
    FileFormatError,
    InvalidInputError,
    NonFiniteError,
    ShapeMismatchError,
)
from headrecon.fitting.dense import (
    DENSE_POINTS,
    DenseMap,
    DenseMapConfig,
    DenseObservations,
    canonical_face_mesh,
    dense_face_size,
    dense_map_for,
    dense_name,
    error_modes,
    initial_dense_map,
    refine_dense_map,
    robust_covariance,
)
from headrecon.landmarks import IBUG68, LandmarkSet
from headrecon.mesh import Mesh
from headrecon.model import Model, ModelInfo
from headrecon.pca import PCAModel


def _rotation(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def _canonical_model(n_modes: int = 0, region_mask=None, seed: int = 0) -> Model:
    """A model whose template IS the canonical face mesh, scaled 9x (cm -> ~mm, so the
    face-mesh cm become roughly a head's mm), rotated 12 deg and shifted; its iBUG
    landmarks are the face-mesh -> iBUG table's points on that template. With
    ``n_modes``, smooth random modes (std 2 mm) give it shape variation."""
    from headrecon.landmarks2d.maps import mesh_to_ibug68_indices

    can = canonical_face_mesh()
    rot = _rotation([0.3, 1.0, 0.1], 12.0)
    mean = 0.9 * can.vertices @ rot.T + np.array([3.0, -5.0, 20.0])
    tri = np.zeros((68, 3), np.int64)
    w = np.zeros((68, 3))
    for r, ids in enumerate(mesh_to_ibug68_indices()):
        tri[r] = ids[0]
        tri[r, : len(ids)] = ids
        w[r, : len(ids)] = 1.0 / len(ids)
    lms = LandmarkSet(IBUG68, tri, w)
    if n_modes:
        rng = np.random.default_rng(seed)
        c = mean.mean(0)
        raw = []
        for _ in range(n_modes):  # low-frequency fields: smooth over the face
            a, f = rng.normal(size=(3, 3)), rng.normal(size=3) / 60.0
            raw.append((np.sin((mean - c) @ f[:, None] + rng.uniform(0, 6)) * (a @ [1, 0, 0]))
                       .reshape(-1))
        q, _ = np.linalg.qr(np.stack(raw, 1))
        basis, var = q, np.full(n_modes, 4.0 * len(mean))  # ~2 mm per vertex per mode
    else:
        basis, var = np.zeros((3 * len(mean), 0)), np.zeros(0)
    regions = {} if region_mask is None else {"face": np.flatnonzero(region_mask)}
    return Model(PCAModel(mean, basis, var, can.faces), landmarks=lms, regions=regions,
                 info=ModelInfo(name="canonical-test",
                                source_id=f"test@1:canonical-{n_modes}-{seed}"))


def test_dense_name_and_face_size():
    assert dense_name(0) == "mp000" and dense_name(467) == "mp467"
    with pytest.raises(InvalidInputError, match="0..467"):
        dense_name(468)
    p = np.array([[0.0, 0.0], [40.0, 10.0], [np.nan, np.nan], [10.0, 90.0]])
    assert dense_face_size(p) == pytest.approx(60.0)  # sqrt(40 * 90), NaN row ignored
    with pytest.raises(ShapeMismatchError):
        dense_face_size(np.zeros((5, 3)))


def test_canonical_mesh_is_in_landmark_order():
    """Face-mesh points with a known place: 1 nose tip (front-most of the midline), 152
    chin (lowest), 33 / 263 the subject's right / left outer eye corners (x < 0 / x > 0),
    10 the top of the forehead (highest)."""
    v = canonical_face_mesh().vertices
    assert v.shape == (DENSE_POINTS, 3)
    assert np.argmin(v[:, 1]) == 152 and np.argmax(v[:, 1]) == 10
    assert v[33, 0] < -30 and v[263, 0] > 30 and abs(v[33, 1] - v[263, 1]) < 1e-6
    assert abs(v[1, 0]) < 1e-6 and v[1, 2] > np.percentile(v[:, 2], 99)


def _random_map(rng, n=300):
    ids = np.sort(rng.choice(DENSE_POINTS, n, replace=False))
    w = rng.dirichlet(np.ones(3), n)
    a = rng.normal(size=(n, 2, 2)) * 0.01
    cov = a @ a.transpose(0, 2, 1) + np.eye(2) * 1e-5
    return DenseMap(ids, rng.integers(0, 1000, (n, 3)), w, cov, "abc123", DENSE_POINTS - n,
                    "test")


def test_save_load_round_trip_keeps_order(tmp_path, rng):
    m = _random_map(rng)
    path = m.save(tmp_path / "map.npz")
    back = DenseMap.load(path)
    for k in ("point_ids", "triangles", "weights", "covariance"):
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    assert (back.model_digest, back.n_dropped, back.source, back.format_version) == \
        ("abc123", m.n_dropped, "test", 1)
    lm = back.landmarks()
    assert lm.names == tuple(dense_name(i) for i in m.point_ids)
    np.testing.assert_array_equal(lm.triangles, m.triangles)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError, match="dense map"):
        DenseMap.load(tmp_path / "bad.npz")


def test_map_validation_names_the_problem(rng):
    m = _random_map(rng, 10)
    with pytest.raises(InvalidInputError, match="point_ids: expected sorted unique"):
        DenseMap(m.point_ids[::-1], m.triangles, m.weights, m.covariance, "x", 458, "t")
    with pytest.raises(ShapeMismatchError, match="triangles"):
        DenseMap(m.point_ids, m.triangles[:5], m.weights, m.covariance, "x", 458, "t")
    with pytest.raises(InvalidInputError, match="covariance"):
        DenseMap(m.point_ids, m.triangles, m.weights, -m.covariance, "x", 458, "t")
    with pytest.raises(InvalidInputError, match="n_dropped"):
        DenseMap(m.point_ids, m.triangles, m.weights, m.covariance, "x", 0, "t")
    with pytest.raises(NonFiniteError, match="weights"):
        DenseMap(m.point_ids, m.triangles, m.weights * np.nan, m.covariance, "x", 458, "t")


def test_initial_map_on_the_canonical_template_is_the_identity():
    """Known answer: registering the canonical mesh onto itself (scaled, rotated, moved)
    maps face-mesh point i to template vertex i. Tolerance 0.5 % of the eye-corner
    distance (~0.4 mm): NICP's final residual on an exact target is ~0.05 mm, and the
    stiffness keeps the tangential drift below that."""
    model = _canonical_model()
    dm = initial_dense_map(model, canonical_face_mesh())
    assert len(dm) == DENSE_POINTS and dm.n_dropped == 0 and dm.source == "nicp"
    assert dm.model_digest == model.digest()
    eye = np.linalg.norm(np.subtract(*model.landmarks.subset(["ibug37", "ibug46"])
                                     .positions(model.shape.mean)))
    err = np.linalg.norm(dm.positions(model.shape.mean) - model.shape.mean, axis=1)
    assert err.max() < 0.005 * eye, err.max()
    np.testing.assert_allclose(dm.covariance, np.tile(np.eye(2) * 0.02**2, (468, 1, 1)))


def test_points_outside_the_face_coverage_are_dropped_and_counted():
    """With the coverage cut to the face above the nose tip, the points well below the
    cut (> 8 mm, beyond the border tolerance and the one-ring the coverage adds) are
    dropped, those well above are kept, and n_dropped counts them."""
    can = canonical_face_mesh()
    y = can.vertices[:, 1]
    cut = y[1]
    model = _canonical_model(region_mask=y > cut)
    dm = initial_dense_map(model, can)
    kept = np.zeros(DENSE_POINTS, bool)
    kept[dm.point_ids] = True
    assert dm.n_dropped == DENSE_POINTS - kept.sum() > 50
    assert kept[y > cut + 10].all()
    assert not kept[y < cut - 25].any()


def _observations(model, dm_true, n, rng, cov):
    """Renders of model samples at yaws -30..30 and pitches -10..10 (f 1000 px, 640x480):
    the true points projected plus Gaussian noise of covariance ``cov`` (face-size units²)
    times the face size; the points not in the map are the template vertices."""
    from headrecon.camera import Camera

    ids = dm_true.point_ids
    chol = np.linalg.cholesky(cov)
    verts, K, R, t, pts = [], [], [], [], []
    for _ in range(n):
        c = rng.normal(size=model.shape.n_components)
        v = model.instance(c)
        centre = v.mean(0)
        cam = Camera.orbit(rng.uniform(-30, 30), rng.uniform(-10, 10), 600.0, centre, 1000.0,
                           640, 480)
        p3 = v.copy()
        p3[ids] = dm_true.positions(v)
        p2, _ = cam.project(p3)
        s = dense_face_size(p2)
        p2 = p2 + (rng.normal(size=(len(p2), 2)) @ chol.T) * s
        verts.append(v)
        K.append(cam.K)
        R.append(cam.R)
        t.append(cam.t)
        pts.append(p2)
    pts = np.array(pts)
    pts[0, :20] = np.nan  # undetected points and a missed render are allowed
    pts[1] = np.nan
    return DenseObservations(np.array(verts), np.array(K), np.array(R), np.array(t), pts)


def _visible_fraction(model, dm, obs):
    """(L,) share of the renders in which each mapped point is the first surface hit of
    the ray from the camera centre (trimesh's ray-triangle test: an independent oracle)."""
    import trimesh

    ids_vis = np.zeros(len(dm))
    for v, R, t in zip(obs.vertices, obs.R, obs.t, strict=True):
        mesh = trimesh.Trimesh(v, model.faces, process=False)
        p = dm.positions(v)
        origin = -R.T @ t
        d = p - origin
        dist = np.linalg.norm(d, axis=1)
        loc, ray, _ = mesh.ray.intersects_location(np.tile(origin, (len(p), 1)),
                                                   d / dist[:, None], multiple_hits=True)
        first = np.full(len(p), np.inf)
        np.minimum.at(first, ray, np.linalg.norm(loc - origin, axis=1))
        ids_vis += first >= dist - 0.5
    return ids_vis / obs.n_renders


def test_refinement_recovers_a_known_shift_and_the_noise_covariance(rng):
    """The detector's points sit at a known shift from the initial map (each moved to the
    centroid of one of its vertex's triangles, 2-4 mm away); observations are those
    points projected with noise of a known anisotropic covariance. Refinement must put
    every point that is visible in at least half of the renders (by an independent ray
    test) back: median within 0.1 mm, all within 0.45 mm (noise 0.004 face sizes ~ 0.5 mm
    per render over ~60-120 visible renders, plus grazing views on the sides of a coarse
    mesh; measured 0.03 / 0.34 mm), and recover the covariance: pooled within 5 %, per
    point within 35 % at the 95th percentile (~118 samples per point: a sample
    covariance's relative sd is ~13 %; measured 0.5 % / 28 %)."""
    model = _canonical_model(n_modes=4)
    mean = model.shape.mean
    start = initial_dense_map(model, canonical_face_mesh())
    faces = model.faces
    owner = np.zeros(DENSE_POINTS, np.int64)
    owner[faces[:, 0]] = np.arange(len(faces))
    tri = faces[owner]
    true = DenseMap(start.point_ids, tri, np.full((DENSE_POINTS, 3), 1 / 3), start.covariance,
                    start.model_digest, 0, "truth")
    shift = np.linalg.norm(true.positions(mean) - start.positions(mean), axis=1)
    assert np.median(shift) > 2.0
    cov = np.array([[0.004**2, 0.6 * 0.004 * 0.002], [0.6 * 0.004 * 0.002, 0.002**2]])
    obs = _observations(model, true, 120, rng, cov)
    dm = refine_dense_map(model, start, obs)
    assert dm.source == "refined on 120 renders" and len(dm) == DENSE_POINTS
    vis = _visible_fraction(model, true, obs) >= 0.5
    assert vis.mean() > 0.8  # the test covers most of the face
    err = np.linalg.norm(dm.positions(mean) - true.positions(mean), axis=1)[vis]
    assert err.max() < 0.45 and np.median(err) < 0.1, (np.median(err), err.max())
    c = dm.covariance[vis]
    np.testing.assert_allclose(c.mean(0), cov, rtol=0.05, atol=0.05 * cov[1, 1])
    rel = np.linalg.norm(c - cov, axis=(1, 2)) / np.linalg.norm(cov)
    assert np.median(rel) < 0.2 and np.percentile(rel, 95) < 0.35


def test_error_modes_recover_a_known_low_rank_error_and_the_independent_rest(rng, tmp_path):
    """Detections = exact projections + s (M c + ε) with 3 known modes M (0.01 face sizes
    per point and mode) and independent ε of 0.002 face sizes: over 150 renders the
    estimated modes span M's subspace (principal-angle cosines > 0.995; measured 0.9998),
    reproduce the per-point covariance M Mᵀ (median relative error < 0.25, measured 0.16;
    pooled within 5 %, measured 1 %), the independent rest pooled within 10 % (measured
    5 % low), and survive a save/load."""
    model = _canonical_model(n_modes=2)
    dm = initial_dense_map(model, canonical_face_mesh())
    L, k = len(dm), 3
    M = rng.normal(size=(L, 2, k)) * 0.01
    D = np.array([[0.002 ** 2, 0.0], [0.0, 0.002 ** 2]])
    obs = _observations(model, dm, 150, rng, D)
    pts = obs.points.copy()
    for i in range(obs.n_renders):
        if np.isfinite(pts[i]).all():
            pts[i, dm.point_ids] += (M @ rng.normal(size=k)) * dense_face_size(pts[i])
    obs = DenseObservations(obs.vertices, obs.K, obs.R, obs.t, pts)
    out = error_modes(dm, obs, k)
    assert out.modes.shape == (L, 2, k) and out.mode_covariance.shape == (L, 2, 2)
    q_true, _ = np.linalg.qr(M.reshape(2 * L, k))
    q_est, _ = np.linalg.qr(out.modes.reshape(2 * L, k))
    cosines = np.linalg.svd(q_true.T @ q_est, compute_uv=False)
    assert cosines.min() > 0.995, cosines
    mm_true = np.einsum("lik,ljk->lij", M, M)
    mm_est = np.einsum("lik,ljk->lij", out.modes, out.modes)
    np.testing.assert_allclose(mm_est.mean(0), mm_true.mean(0), rtol=0.05,
                               atol=0.05 * mm_true.mean(0)[1, 1])
    rel = np.linalg.norm(mm_est - mm_true, axis=(1, 2)) / np.linalg.norm(mm_true, axis=(1, 2))
    assert np.median(rel) < 0.25
    np.testing.assert_allclose(out.mode_covariance.mean(0), D, rtol=0.1, atol=0.1 * D[0, 0])
    back = DenseMap.load(out.save(tmp_path / "modes.npz"))
    np.testing.assert_array_equal(back.modes, out.modes)
    np.testing.assert_array_equal(back.mode_covariance, out.mode_covariance)
    assert DenseMap.load(dm.save(tmp_path / "plain.npz")).modes is None
    with pytest.raises(InvalidInputError, match="renders"):
        error_modes(dm, obs.subset(slice(0, 5)), k)
    with pytest.raises(InvalidInputError, match="both or neither"):
        DenseMap(dm.point_ids, dm.triangles, dm.weights, dm.covariance, dm.model_digest,
                 dm.n_dropped, dm.source, modes=M)


def test_robust_covariance_ignores_outliers(rng):
    """10 % gross outliers change a plain second moment by 100x; the trimmed estimate
    stays within 8 % of the true covariance (2,000 samples)."""
    cov = np.array([[4.0, 1.2], [1.2, 1.0]])
    r = rng.multivariate_normal([0, 0], cov, 2000)
    r[:200] = rng.uniform(-60, 60, (200, 2))
    np.testing.assert_allclose(robust_covariance(r), cov, rtol=0.08, atol=0.08)


def test_bad_inputs_give_clear_errors(rng):
    model = _canonical_model()
    can = canonical_face_mesh()
    with pytest.raises(ShapeMismatchError, match="468-vertex face mesh"):
        initial_dense_map(model, Mesh(can.vertices[:400], can.faces[(can.faces < 400).all(1)]))
    with pytest.raises(InvalidInputError, match="iBUG"):
        initial_dense_map(model.replace(landmarks=LandmarkSet.empty()), can)
    with pytest.raises(NonFiniteError, match="mean"):
        PCAModel(np.full((468, 3), np.nan), np.zeros((1404, 0)), np.zeros(0), can.faces)
    with pytest.raises(InvalidInputError, match="max_distance"):
        DenseMapConfig(max_distance=0)
    dm = initial_dense_map(model, can)
    v = np.tile(model.shape.mean, (2, 1, 1))
    K, R, t = np.tile(np.eye(3), (2, 1, 1)), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3))
    with pytest.raises(ShapeMismatchError, match="points"):
        DenseObservations(v, K, R, t, np.zeros((2, 68, 2)))
    with pytest.raises(ShapeMismatchError, match="K"):
        DenseObservations(v, K[:1], R, t, np.zeros((2, 468, 2)))
    bad = v.copy()
    bad[0, 3] = np.nan
    with pytest.raises(NonFiniteError, match="vertices"):
        DenseObservations(bad, K, R, t, np.zeros((2, 468, 2)))
    obs = DenseObservations(v[:, :400], K, R, t, np.zeros((2, 468, 2)))
    with pytest.raises(ShapeMismatchError, match="468 vertices per render"):
        refine_dense_map(model, dm, obs)
    other = model.replace(shape=PCAModel(model.shape.mean + 0.05, model.shape.basis,
                                         model.shape.variances, model.faces))
    with pytest.raises(InvalidInputError, match="shape probe"):
        refine_dense_map(other, dm, DenseObservations(v, K, R, t, np.zeros((2, 468, 2))))


def test_without_a_refined_map_dense_map_for_stops_naming_the_command(tmp_path):
    """No silent fallback: a model with no refined map gets an error that names the
    command building it and the opt-in, and nothing is built or written."""
    from headrecon.errors import MissingArtifactError

    model = _canonical_model()
    with pytest.raises(MissingArtifactError,
                       match="headrecon models dense-map canonical-test.*allow_initial_map"
                       ) as e:
        dense_map_for(model, cache_dir=tmp_path)
    assert e.value.command == "headrecon models dense-map canonical-test"
    assert not (tmp_path / "artifacts").exists()


def test_dense_map_for_builds_once_into_the_store_and_reuses(tmp_path, caplog):
    """Asked for (``allow_initial_map``), the initial map is built once and reused."""
    from headrecon.artifacts import ArtifactStore

    model = _canonical_model()
    with caplog.at_level("WARNING", logger="headrecon.fitting.dense"):
        a = dense_map_for(model, cache_dir=tmp_path, allow_initial_map=True)
    assert "unrefined" in caplog.text and a.source == "nicp"
    assert a.artifact["kind"] == "dense-map-initial"
    assert a.artifact["source_id"] == model.info.source_id
    (rec,) = list(ArtifactStore(tmp_path / "artifacts", read_only=()).records())
    mtime = (tmp_path / "artifacts" / "dense-map-initial" / rec["payload"]).stat().st_mtime_ns
    b = dense_map_for(model, cache_dir=tmp_path, allow_initial_map=True)
    assert (tmp_path / "artifacts" / "dense-map-initial" / rec["payload"]).stat(
        ).st_mtime_ns == mtime
    np.testing.assert_array_equal(a.weights, b.weights)


_DEFAULT_DETECTOR = "mesh+second-pass+mirror"  # LandmarkerConfig().points_key


def _refined(model, detector=_DEFAULT_DETECTOR, factor=2.0):
    from dataclasses import replace

    base = initial_dense_map(model, canonical_face_mesh())
    return replace(base, source="refined on 3 renders", covariance=base.covariance * factor,
                   detector=detector)


def test_a_refined_map_is_found_by_the_declared_source_id(tmp_path):
    """The refined map is keyed by the model's source id and its detector — not by a
    digest: the same model built elsewhere (every float off in the last bits) declares the
    same id and finds it; a model with another id does not."""
    from headrecon.fitting.dense import find_refined_map, store_refined_map

    model = _canonical_model(n_modes=4)
    refined = _refined(model)
    art = store_refined_map(refined, model, cache_dir=tmp_path)
    rng = np.random.default_rng(0)
    s = model.shape
    elsewhere = model.replace(shape=PCAModel(
        s.mean + 1e-9 * rng.standard_normal(s.mean.shape),
        s.basis * (1 + 1e-9 * rng.standard_normal(s.basis.shape)), s.variances, s.faces))
    assert elsewhere.digest() != model.digest()
    got = dense_map_for(elsewhere, cache_dir=tmp_path)
    assert got.refined and got.artifact["key"] == art.key
    np.testing.assert_array_equal(got.covariance, refined.covariance)
    assert find_refined_map(_canonical_model(n_modes=4, seed=1), cache_dir=tmp_path) is None


def test_a_stored_map_of_another_shape_is_an_error_naming_it(tmp_path):
    """The shape probe is a check on loading, not a fallback: a model that declares the
    source id of another mean (moved by 0.05 mm) gets an error naming the file and the
    model, never a silent map."""
    from headrecon.artifacts import ArtifactError
    from headrecon.fitting.dense import store_refined_map

    model = _canonical_model(n_modes=4)
    art = store_refined_map(_refined(model), model, cache_dir=tmp_path)
    moved = model.replace(shape=PCAModel(model.shape.mean + 0.05, model.shape.basis,
                                         model.shape.variances, model.faces))
    with pytest.raises(ArtifactError, match=f"{art.path}.*canonical-test.*shape probe"):
        dense_map_for(moved, cache_dir=tmp_path)


def test_dense_map_for_landmarker_takes_the_map_of_its_detections(tmp_path, caplog):
    """A map refined on the attention mesh's detections (its own key, as `headrecon
    models dense-map --landmarker attention` writes it) serves that landmarker, the
    default map the default landmarker; with no map of its own the attention landmarker
    gets the default map and a warning, and nothing is written."""
    from headrecon.artifacts import ArtifactStore
    from headrecon.fitting.dense import (
        dense_map_for_landmarker,
        find_refined_map,
        store_refined_map,
    )
    from headrecon.landmarks2d import LandmarkerConfig

    model = _canonical_model(n_modes=4)
    att = LandmarkerConfig(model="attention")
    store_refined_map(_refined(model), model, cache_dir=tmp_path)
    assert find_refined_map(model, cache_dir=tmp_path, detector=att.points_key) is None
    with caplog.at_level("WARNING", logger="headrecon.fitting.dense"):
        got = dense_map_for_landmarker(model, att, cache_dir=tmp_path)
    assert got.detector == _DEFAULT_DETECTOR and "no dense map" in caplog.text
    assert len(list(ArtifactStore(tmp_path / "artifacts", read_only=()).records())) == 1
    mine = _refined(model, att.points_key, 3.0)
    store_refined_map(mine, model, cache_dir=tmp_path)
    got = dense_map_for_landmarker(model, att, cache_dir=tmp_path)
    assert got.detector == att.points_key
    np.testing.assert_array_equal(got.covariance, mine.covariance)
    assert dense_map_for_landmarker(model, cache_dir=tmp_path).detector == _DEFAULT_DETECTOR


def test_committed_synthetic_map_serves_the_synthetic_default(tmp_path):
    """The shipped map of the synthetic default's face model is found for the default as
    built here by its declared source id. The PCA basis (and so Model.digest()) changes in
    the last bits with the BLAS thread count, and the mean too on a CPU with other SIMD
    kernels (AVX-512 against AVX2: seen 2026-12-23, when the map was not found by the
    digest); the shape probe still matches."""
    from headrecon.fitting.dense import mean_probe
    from headrecon.synthetic import default_models

    face = default_models(tmp_path).face_model
    dm = dense_map_for(face, cache_dir=tmp_path / "cache")
    assert dm.refined, dm.source
    assert mean_probe(face).matches(dm.probe)
    assert dm.artifact["source_id"] == face.info.source_id and "data/artifacts" in \
        dm.artifact["path"]
    assert len(dm) + dm.n_dropped == DENSE_POINTS and len(dm) >= 460
    assert (dm.covariance[:, 0, 0] > 0).all()
    # the map refined on the attention mesh's detections (headrecon fit's default) too
    from headrecon.fitting.dense import dense_map_for_landmarker
    from headrecon.landmarks2d import LandmarkerConfig

    att = LandmarkerConfig(model="attention")
    da = dense_map_for_landmarker(face, att, cache_dir=tmp_path / "cache")
    assert da.refined and da.detector == att.points_key
    assert not np.array_equal(da.weights, dm.weights)
    assert not (tmp_path / "cache" / "artifacts").exists()  # nothing had to be built


def test_ict_facekit_map_ships_for_the_import_with_and_without_ear_landmarks(ict_model,
                                                                             tmp_path):
    """A map depends on the mean, regions and iBUG-68 landmarks; `headrecon models import`
    adds ear landmarks (another source id), and both ids find the shipped refined map."""
    from headrecon.ears import with_ear_landmarks

    for m in (ict_model, with_ear_landmarks(ict_model)):
        dm = dense_map_for(m, cache_dir=tmp_path)
        assert dm.refined and dm.artifact["source_id"] == m.info.source_id


def test_mean_digest_ignores_modes_and_landmarks_other_than_ibug(tmp_path):
    """The map depends on the mean, the triangles, the regions and the iBUG points; a model
    given ear landmarks (as ``headrecon models import`` does) keeps its refined map."""
    from headrecon.fitting.dense import mean_digest
    from headrecon.landmarks import LandmarkSet

    model = _canonical_model(n_modes=4)
    lm = model.landmarks
    ear = LandmarkSet(lm.names + ("ear_extra",), np.vstack([lm.triangles, lm.triangles[:1]]),
                      np.vstack([lm.weights, lm.weights[:1]]))
    with_ear = model.replace(landmarks=ear)
    assert with_ear.digest() != model.digest()
    assert mean_digest(with_ear) == mean_digest(model)
    moved = LandmarkSet(lm.names, lm.triangles, lm.weights[:, ::-1])  # the iBUG points move
    assert mean_digest(model.replace(landmarks=moved)) != mean_digest(model)
