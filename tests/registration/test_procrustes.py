import numpy as np
import pytest
import torch

from headrecon.errors import InvalidInputError, ShapeMismatchError
from headrecon.registration import (
    SimilarityTransform,
    generalized_procrustes,
    geometric_median,
    procrustes,
    rigid_procrustes,
    trimmed_procrustes,
)
from headrecon.registration.testing import known_similarity


def random_rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def test_recovers_a_known_similarity_exactly(rng):
    x = rng.normal(size=(50, 3)) * 40
    t = SimilarityTransform(random_rotation(rng), rng.normal(size=3) * 30, 1.37)
    est = procrustes(x, t.apply(x))
    # Noise-free data: the closed form is exact up to float64 round-off.
    np.testing.assert_allclose(est.rotation, t.rotation, atol=1e-10)
    np.testing.assert_allclose(est.translation, t.translation, atol=1e-8)
    assert est.scale == pytest.approx(t.scale, rel=1e-12)


def test_rigid_fit_keeps_unit_scale_and_never_reflects(rng):
    x = rng.normal(size=(30, 3))
    mirrored = x * np.array([-1.0, 1.0, 1.0])
    est = rigid_procrustes(x, mirrored)
    assert est.scale == 1.0
    assert np.linalg.det(est.rotation) == pytest.approx(1.0)
    refl = procrustes(x, mirrored, allow_reflection=True, scale=False)
    assert np.linalg.det(refl.rotation) == pytest.approx(-1.0)
    np.testing.assert_allclose(refl.apply(x), mirrored, atol=1e-10)


def test_weights_ignore_outliers(rng):
    x = rng.normal(size=(40, 3)) * 20
    t = known_similarity()
    y = t.apply(x)
    y[:5] += 500.0  # gross outliers
    w = np.ones(40)
    w[:5] = 0.0
    est = procrustes(x, y, weights=w)
    np.testing.assert_allclose(est.matrix, t.matrix, atol=1e-8)
    assert not np.allclose(procrustes(x, y).matrix, t.matrix, atol=1e-2)


def test_inverse_compose_matrix_and_torch_round_trip(rng):
    a = SimilarityTransform(random_rotation(rng), rng.normal(size=3), 0.7)
    b = SimilarityTransform(random_rotation(rng), rng.normal(size=3), 2.1)
    p = rng.normal(size=(10, 3))
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-12)
    np.testing.assert_allclose(SimilarityTransform.from_matrix(a.matrix).matrix, a.matrix)
    pt = torch.tensor(p, dtype=torch.float32)
    out = a.apply(pt)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), a.apply(p), atol=1e-5)
    est = procrustes(pt, a.apply(pt))
    assert est.scale == pytest.approx(0.7, rel=1e-5)


def test_bad_inputs_name_the_problem():
    with pytest.raises(ShapeMismatchError, match="target"):
        procrustes(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(InvalidInputError, match="at least 3"):
        procrustes(np.eye(3)[:2], np.eye(3)[:2])
    with pytest.raises(InvalidInputError, match="scale"):
        SimilarityTransform(np.eye(3), np.zeros(3), -1.0)


def test_gpa_removes_known_poses_and_recovers_the_shapes(rng):
    base = rng.normal(size=(60, 3)) * 30
    # Shapes = base + small non-rigid variation, each under a random similarity.
    shapes_true = np.stack([base + rng.normal(size=base.shape) * 0.5 for _ in range(8)])
    poses = [SimilarityTransform(random_rotation(rng), rng.normal(size=3) * 50,
                                 float(rng.uniform(0.8, 1.2))) for _ in range(8)]
    posed = np.stack([p.apply(s) for p, s in zip(poses, shapes_true, strict=True)])
    res = generalized_procrustes(posed)
    assert res.converged
    # The aligned shapes are the true ones up to one common similarity: align the
    # result's mean to the truth's mean and compare every shape (tolerance: a few % of
    # the 0.5 mm variation, the similarity GPA also absorbs part of it).
    common = procrustes(res.mean, shapes_true.mean(0))
    err = np.abs(common.apply(res.aligned) - shapes_true).max()
    assert err < 0.6, err
    # Consistency: transforms map each input onto its aligned copy.
    for t, s, a in zip(res.transforms, posed, res.aligned, strict=True):
        np.testing.assert_allclose(t.apply(s), a, atol=1e-9)
    # Rigid GPA of rigidly posed copies of one shape gives zero residual.
    rigid = np.stack([SimilarityTransform(random_rotation(rng), rng.normal(size=3)).apply(base)
                      for _ in range(5)])
    r2 = generalized_procrustes(rigid, scale=False)
    assert r2.rms < 1e-8
    assert np.linalg.norm(r2.mean - rigid[0]) < 1e-6  # gauge: the first shape's pose


def test_gpa_rejects_bad_shapes():
    with pytest.raises(ShapeMismatchError):
        generalized_procrustes(np.zeros((3, 4)))


def test_trimmed_procrustes_recovers_a_similarity_past_outliers_and_nan_rows(rng):
    x = rng.normal(size=(40, 3)) * 20
    t = known_similarity()
    y = t.apply(x)
    y[:4] += rng.normal(size=(4, 3)) * 300.0  # 10 % gross outliers, within the 20 % trimmed
    y[4] = np.nan  # a pair without a target point is left out, not an error
    est, inliers = trimmed_procrustes(x, y, keep=0.8, rounds=3)
    # Noise-free inliers: once the outliers are trimmed the fit is exact up to round-off.
    np.testing.assert_allclose(est.matrix, t.matrix, atol=1e-8)
    assert not inliers[:5].any()
    assert inliers.sum() >= 28  # the 0.8 quantile of 35 residuals keeps at least 28
    plain, every = trimmed_procrustes(x[5:], y[5:], rounds=0)
    np.testing.assert_allclose(plain.matrix, procrustes(x[5:], y[5:]).matrix, atol=1e-12)
    assert every.all()


def test_trimmed_procrustes_stops_before_keeping_too_few_pairs(rng):
    x = rng.normal(size=(4, 3))
    y = known_similarity().apply(x)
    # keep 0.5 of 4 pairs would leave 2 (< min_points 3): the plain fit stands.
    est, inliers = trimmed_procrustes(x, y, keep=0.5, rounds=2)
    assert inliers.all()
    np.testing.assert_allclose(est.matrix, known_similarity().matrix, atol=1e-8)
    with pytest.raises(ShapeMismatchError):
        trimmed_procrustes(x, y[:3])
    with pytest.raises(InvalidInputError):
        trimmed_procrustes(x, y, keep=0.0)


def test_geometric_median_of_a_symmetric_set_and_its_robustness(rng):
    # The vertices of a regular octahedron around c: by symmetry the median is c.
    c = np.array([3.0, -2.0, 5.0])
    pts = c + np.vstack([np.eye(3), -np.eye(3)]) * 7.0
    np.testing.assert_allclose(geometric_median(pts), c, atol=1e-6)
    # Breakdown point 1/2: two far points among nine move it a little, the mean a lot.
    cloud = np.vstack([rng.normal(size=(7, 3)), [[1e4, 0, 0], [1e4, 0, 0]]])
    assert np.linalg.norm(geometric_median(cloud)) < 2.0
    assert np.linalg.norm(cloud.mean(0)) > 1e3
    with pytest.raises(ShapeMismatchError):
        geometric_median(np.zeros((3, 2)))
