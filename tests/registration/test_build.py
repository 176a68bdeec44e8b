"""PCA building recovers a known model from its own samples."""

import numpy as np
import pytest
import torch
from scipy.linalg import subspace_angles

from headrecon import Mesh, PCAModel
from headrecon.errors import InvalidInputError
from headrecon.registration import SimilarityTransform, build_model, procrustes

from ..helpers import grid_faces

V_SIDE = 10
LAM = np.array([100.0, 50.0, 25.0, 12.0, 6.0])  # mm², well separated


def _rigid_directions(mean: np.ndarray) -> np.ndarray:
    """(3V, 6) infinitesimal translations and rotations of ``mean`` about its centroid."""
    c = mean - mean.mean(0)
    cols = []
    for k in range(3):
        t = np.zeros_like(mean)
        t[:, k] = 1.0
        cols.append(t.ravel())
    for k in range(3):
        axis = np.eye(3)[k]
        cols.append(np.cross(axis, c).ravel())
    return np.stack(cols, 1)


def _known_model(rng) -> PCAModel:
    gx, gy = np.meshgrid(np.linspace(0, 120, V_SIDE), np.linspace(0, 150, V_SIDE))
    mean = np.stack([gx.ravel(), gy.ravel(), 20 * np.sin(gx.ravel() / 40)], 1)
    # A basis orthogonal to rigid motions of the mean, so GPA does not remove any of it.
    r, _ = np.linalg.qr(_rigid_directions(mean))
    a = rng.normal(size=(3 * len(mean), len(LAM)))
    a -= r @ (r.T @ a)
    u, _ = np.linalg.qr(a)
    return PCAModel(mean, u, LAM, grid_faces(V_SIDE, V_SIDE))


def test_samples_rebuild_the_model_within_sampling_error(rng):
    """N = 2000 noise-free samples: the sample covariance of the coefficients has
    relative variance errors of sd sqrt(2 / (N - 1)) = 3.2 % (Gaussian data); the
    principal subspace is exact (the samples span it). Allowed: 4 sd per variance."""
    model = _known_model(rng)
    n = 2000
    x = model.sample(n, torch.Generator().manual_seed(7))
    built = build_model(x, model.faces, n_components=len(LAM), align=False).shape
    sd = np.sqrt(2.0 / (n - 1))
    rel = built.variances / LAM - 1.0
    assert np.abs(rel).max() < 4 * sd, rel
    assert np.sqrt(np.mean(rel**2)) < 2 * sd
    assert np.sin(subspace_angles(built.basis, model.basis)).max() < 1e-9
    np.testing.assert_allclose(built.mean, model.mean, atol=4 * np.sqrt(LAM.sum() / n))


def test_subspace_angle_with_noise_matches_first_order_theory(rng):
    """With isotropic noise sigma² = 1 mm² in all D = 3V - K other directions, first-order
    perturbation theory gives sum_i sin²(theta_i) ≈ sum_i (D / N) lambda_i sigma² /
    (lambda_i - sigma²)² — 0.247² here; measured 0.22 (ratio 0.88). Allowed: 0.6–1.4×."""
    model = _known_model(rng)
    n, sigma = 2000, 1.0
    x = model.sample(n, torch.Generator().manual_seed(3))
    x = x + sigma * rng.normal(size=x.shape)
    built = build_model(x, model.faces, n_components=len(LAM), align=False).shape
    d = 3 * model.n_vertices - len(LAM)
    theory = np.sqrt(np.sum(d / n * LAM * sigma**2 / (LAM - sigma**2) ** 2))
    got = np.sqrt(np.sum(np.sin(subspace_angles(built.basis, model.basis)) ** 2))
    assert 0.6 * theory < got < 1.4 * theory, (got, theory)
    # Variances: lambda + sigma² to within 4 sampling sd (plus the small noise bias).
    rel = built.variances / (LAM + sigma**2) - 1.0
    assert np.abs(rel).max() < 4 * np.sqrt(2.0 / (n - 1)) + 0.02


def test_gpa_removes_random_poses_before_pca(rng):
    """Posed copies (random rotations up to ~30°, translations, no scale) of samples
    rebuild the same model: GPA takes out the pose, PCA finds the shape modes."""
    model = _known_model(rng)
    n = 600
    x = model.sample(n, torch.Generator().manual_seed(11))
    meshes = []
    for s in x:
        w = rng.normal(size=3) * 0.3
        th = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
        r = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
        pose = SimilarityTransform(r, rng.normal(size=3) * 100)
        meshes.append(Mesh(pose.apply(s), model.faces))
    built = build_model(meshes, n_components=len(LAM))
    assert built.info.extra["build"]["gpa_converged"]
    # The built model lives in the first mesh's pose: bring the true model there.
    to_built = procrustes(model.mean, built.shape.mean, scale=False)
    truth = model.transform(to_built.rotation, to_built.translation)
    ang = np.sin(subspace_angles(built.shape.basis, truth.basis)).max()
    # Measured 1.7e-4: the modes are orthogonal to rigid motions only to first order at the
    # true mean, GPA aligns to the sample mean; allowed 1e-2.
    assert ang < 1e-2, ang
    rel = built.shape.variances / LAM - 1.0
    assert np.abs(rel).max() < 4 * np.sqrt(2.0 / (n - 1)) + 0.02, rel
    # Without alignment the pose dominates the first modes.
    unaligned = build_model(meshes, n_components=len(LAM), align=False)
    assert unaligned.shape.variances[0] > 10 * LAM[0]


def test_component_count_by_variance_ratio(rng):
    model = _known_model(rng)
    x = model.sample(500, torch.Generator().manual_seed(5))
    m = build_model(x, model.faces, variance_ratio=0.8, align=False)
    ratio = m.shape.explained_variance_ratio()  # of the kept modes
    full = build_model(x, model.faces, align=False).shape
    cum = np.cumsum(full.variances) / full.variances.sum()
    k = m.shape.n_components
    assert cum[k - 1] >= 0.8 and (k == 1 or cum[k - 2] < 0.8)
    assert ratio[-1] == pytest.approx(1.0)
    assert m.info.extra["build"]["n_components"] == k


def test_build_rejects_bad_input(rng):
    with pytest.raises(InvalidInputError, match="faces"):
        build_model(np.zeros((3, 4, 3)))
    with pytest.raises(InvalidInputError, match="at least 2"):
        build_model(np.zeros((1, 4, 3)), np.array([[0, 1, 2]]))


# ------------------------------------------------------------------ streaming GPA + PCA
def _posed(rng, x: np.ndarray, scale: bool = False) -> np.ndarray:
    """Copies of ``x`` (N, V, 3) under random rotations (~30°), translations and, with
    ``scale``, sizes 0.8–1.25."""
    out = np.empty_like(x)
    for i, s in enumerate(x):
        w = rng.normal(size=3) * 0.3
        th = np.linalg.norm(w)
        k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
        r = np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k
        c = rng.uniform(0.8, 1.25) if scale else 1.0
        out[i] = SimilarityTransform(r, rng.normal(size=3) * 100, c).apply(s)
    return out


@pytest.mark.parametrize("scale", [False, True])
@pytest.mark.parametrize("with_reference", [False, True])
def test_streaming_gpa_equals_in_memory_gpa(rng, scale, with_reference):
    """The same alternation over batches: same iterations, mean, transforms and RMS up to
    float rounding (measured ~1e-13 mm; allowed 1e-8 mm / 1e-10)."""
    from headrecon.registration import generalized_procrustes, generalized_procrustes_stream
    from headrecon.shape_source import ShapeSource

    model = _known_model(rng)
    x = _posed(rng, model.sample(45, torch.Generator().manual_seed(2)), scale)
    w = rng.uniform(0.0, 1.0, model.n_vertices)
    ref = model.mean if with_reference else None
    a = generalized_procrustes(x, weights=w, scale=scale, reference=ref)
    b = generalized_procrustes_stream(ShapeSource.from_array(x, batch_size=7), weights=w,
                                      scale=scale, reference=ref)
    assert (b.n_iterations, b.converged) == (a.n_iterations, a.converged)
    assert b.converged
    np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-8)
    assert b.rms == pytest.approx(a.rms, rel=1e-10)
    for ta, tb in zip(a.transforms, b.transforms, strict=True):
        np.testing.assert_allclose(tb.rotation, ta.rotation, atol=1e-10)
        np.testing.assert_allclose(tb.translation, ta.translation, atol=1e-8)
        assert tb.scale == pytest.approx(ta.scale, rel=1e-10)
    src = ShapeSource.from_array(x, batch_size=7)
    aligned = np.concatenate([s for _, s in b.aligned(src).batches("check")])
    np.testing.assert_allclose(aligned, a.aligned, rtol=0, atol=1e-8)
    np.testing.assert_allclose(b.aligned_mean, a.aligned.mean(0), rtol=0, atol=1e-8)


def test_streaming_build_equals_in_memory_build(rng):
    """build_model on a ShapeSource (streaming GPA + block-Gram PCA) gives the in-memory
    model: mean, eigenvalues, components up to sign (tolerances: float rounding only)."""
    from headrecon.shape_source import ShapeSource

    model = _known_model(rng)
    meshes = _posed(rng, model.sample(70, torch.Generator().manual_seed(4)))
    a = build_model(meshes, model.faces, n_components=len(LAM))
    b = build_model(ShapeSource.from_array(meshes, batch_size=8), model.faces,
                    n_components=len(LAM), block_size=24)
    np.testing.assert_allclose(b.shape.mean, a.shape.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(b.shape.variances, a.shape.variances, rtol=1e-9)
    assert np.sin(subspace_angles(a.shape.basis, b.shape.basis)).max() < 1e-8
    dots = np.abs((a.shape.basis * b.shape.basis).sum(0))
    np.testing.assert_allclose(dots, 1.0, atol=1e-8)
    ea, eb = a.info.extra["build"], b.info.extra["build"]
    assert (ea["streaming"], eb["streaming"]) == (False, True)
    assert eb["gpa_iterations"] == ea["gpa_iterations"] and eb["gpa_converged"]
    assert (eb["batch_size"], eb["block_size"]) == (8, 24)
    # All modes by variance share as well.
    full_a = build_model(meshes, model.faces, variance_ratio=0.95)
    full_b = build_model(ShapeSource.from_array(meshes, batch_size=8), model.faces,
                         variance_ratio=0.95, block_size=24)
    assert full_b.shape.n_components == full_a.shape.n_components
    np.testing.assert_allclose(full_b.shape.variances, full_a.shape.variances, rtol=1e-9)


def test_streaming_build_rejects_bad_input(rng):
    from headrecon.shape_source import ShapeSource

    with pytest.raises(InvalidInputError, match="faces"):
        build_model(ShapeSource.from_array(np.ones((3, 4, 3))))
    with pytest.raises(InvalidInputError, match="at least 2"):
        build_model(ShapeSource.from_array(np.ones((1, 4, 3))), np.array([[0, 1, 2]]))
