import numpy as np
import pytest

from headrecon import InvalidInputError, PCAModel, ShapeMismatchError, fit_pca
from headrecon.errors import NonFiniteError

from .helpers import random_model


def test_instance_and_coefficients_round_trip(rng):
    m = random_model(rng).shape
    c = rng.standard_normal((4, m.n_components))
    x = m.instance(c)
    assert x.shape == (4, m.n_vertices, 3)
    np.testing.assert_allclose(m.coefficients(x), c, atol=1e-10)
    # A single shape works the same.
    np.testing.assert_allclose(m.coefficients(x[0]), c[0], atol=1e-10)


def test_instance_is_mean_plus_scaled_basis(rng):
    m = random_model(rng).shape
    c = rng.standard_normal(m.n_components)
    expected = m.mean.reshape(-1) + m.basis @ (np.sqrt(m.variances) * c)
    np.testing.assert_allclose(m.instance(c).reshape(-1), expected, atol=1e-12)


def test_noisy_coefficients_shrink_towards_prior(rng):
    m = random_model(rng).shape
    c = rng.standard_normal(m.n_components)
    x = m.instance(c)
    c_noisy = m.coefficients(x, noise_variance=5.0)
    # posterior mean = lambda / (lambda + sigma^2) * c for an orthonormal basis
    np.testing.assert_allclose(c_noisy, c * m.variances / (m.variances + 5.0), atol=1e-10)


def test_project_removes_out_of_model_component(rng):
    m = random_model(rng).shape
    c = rng.standard_normal(m.n_components)
    x = m.instance(c)
    d = rng.standard_normal(x.size)
    d -= m.basis @ (m.basis.T @ d)  # orthogonal to the model
    np.testing.assert_allclose(m.project(x + d.reshape(x.shape)), x, atol=1e-9)


def test_sample_is_seeded(generator):
    import torch

    m = random_model(np.random.default_rng(0)).shape
    a = m.sample(3, torch.Generator().manual_seed(7))
    b = m.sample(3, torch.Generator().manual_seed(7))
    np.testing.assert_array_equal(a, b)


def test_sample_statistics_match_variances(generator):
    m = random_model(np.random.default_rng(0)).shape
    x = m.sample(4000, generator)
    c = m.coefficients(x)
    # Coefficients of samples are N(0, I): the sample variance of 4000 draws has a
    # relative standard error sqrt(2/4000) ~ 2.2%; 10% is > 4 sigma.
    np.testing.assert_allclose(c.var(0), 1.0, rtol=0.1)
    np.testing.assert_allclose(c.mean(0), 0.0, atol=0.07)


def test_log_prob_is_standard_normal(rng):
    m = random_model(rng).shape
    c = rng.standard_normal(m.n_components)
    from scipy.stats import norm

    assert m.log_prob(c) == pytest.approx(norm.logpdf(c).sum())


def test_truncate(rng):
    m = random_model(rng).shape
    t = m.truncate(3)
    assert t.n_components == 3
    np.testing.assert_array_equal(t.basis, m.basis[:, :3])
    with pytest.raises(InvalidInputError, match="n_components"):
        m.truncate(99)


def test_marginal_preserves_distribution(rng):
    m = random_model(rng).shape
    ids = np.array([3, 10, 11, 40])
    mm = m.marginal(ids)
    rows = (3 * ids[:, None] + np.arange(3)).ravel()
    a = m.scaled_basis[rows]
    np.testing.assert_allclose(mm.scaled_basis @ mm.scaled_basis.T, a @ a.T, atol=1e-9)
    np.testing.assert_allclose(mm.mean, m.mean[ids])
    assert mm.orthonormality_error() < 1e-10


def test_transform_rotates_mean_and_basis(rng):
    from scipy.spatial.transform import Rotation

    m = random_model(rng).shape
    r = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    t = np.array([1.0, 2.0, 3.0])
    mt = m.transform(r, t, scale=2.0)
    c = rng.standard_normal(m.n_components)
    np.testing.assert_allclose(mt.instance(c), 2.0 * m.instance(c) @ r.T + t, atol=1e-9)
    assert mt.orthonormality_error() < 1e-10


def test_fit_pca_recovers_rank_and_mean(rng):
    m = random_model(rng).shape
    x = m.instance(rng.standard_normal((200, m.n_components)))
    fitted = fit_pca(x, m.faces)
    assert fitted.n_components == m.n_components  # rank of the data
    np.testing.assert_allclose(fitted.mean, x.mean(0))
    assert fit_pca(x, m.faces, n_components=2).n_components == 2
    k = fit_pca(x, m.faces, variance_ratio=0.5).n_components
    assert 1 <= k < m.n_components


def test_validation_messages(rng):
    m = random_model(rng).shape
    with pytest.raises(ShapeMismatchError, match=r"expected shape \(K,\) or \(N, K\)"):
        m.instance(np.zeros(m.n_components + 1))
    with pytest.raises(NonFiniteError, match="NaN"):
        m.instance(np.full(m.n_components, np.nan))
    with pytest.raises(ShapeMismatchError, match="basis"):
        PCAModel(m.mean, m.basis[:-3], m.variances, m.faces)
    with pytest.raises(InvalidInputError, match="non-negative"):
        PCAModel(m.mean, m.basis, -m.variances, m.faces)
    with pytest.raises(InvalidInputError, match="faces"):
        PCAModel(m.mean, m.basis, m.variances, m.faces + 10_000)


def test_model_is_immutable(rng):
    m = random_model(rng).shape
    with pytest.raises(ValueError):
        m.mean[0, 0] = 1.0


def test_posterior_matches_dense_gp_regression(rng):
    """Eqs. 17–18 evaluated with dense kernels agree with the low-rank posterior."""
    m = random_model(rng).shape
    ids = np.array([0, 7, 20, 33])
    truth = m.instance(rng.standard_normal(m.n_components))
    obs = truth[ids] + 0.1 * rng.standard_normal((len(ids), 3))
    s2 = 0.5
    post = m.posterior(ids, obs, noise_variance=s2)
    k = m.scaled_basis @ m.scaled_basis.T  # dense 3V x 3V (small here)
    rows = (3 * ids[:, None] + np.arange(3)).ravel()
    kxx = k[np.ix_(rows, rows)] + s2 * np.eye(len(rows))
    kx = k[:, rows]
    mean = m.mean.ravel() + kx @ np.linalg.solve(kxx, (obs - m.mean[ids]).ravel())
    cov = k - kx @ np.linalg.solve(kxx, kx.T)
    np.testing.assert_allclose(post.mean.ravel(), mean, atol=1e-8)
    np.testing.assert_allclose(post.scaled_basis @ post.scaled_basis.T, cov, atol=1e-8)


def test_posterior_with_small_noise_interpolates_observations(rng):
    m = random_model(rng).shape
    truth = m.instance(rng.standard_normal(m.n_components))
    ids = np.arange(0, m.n_vertices, 3)  # many observations pin every mode
    post = m.posterior(ids, truth[ids], noise_variance=1e-6)
    np.testing.assert_allclose(post.mean, truth, atol=1e-3)


# ----------------------------------------------------------------------- streaming PCA
def _spread_data(rng, n: int, v: int) -> np.ndarray:
    """(n, v, 3) shapes about 100 mm from the origin with decaying per-vertex spread, so
    the eigenvalues are distinct (components are defined up to sign) and well above the
    rank tolerance."""
    sd = np.linspace(5.0, 0.2, v)[None, :, None]
    return 100.0 + sd * rng.normal(size=(n, v, 3)) * rng.uniform(0.5, 2.0, size=(n, 1, 1))


def _assert_same_pca(a: PCAModel, b: PCAModel) -> None:
    """Both routes decompose the same float64 matrix; only the summation order differs,
    so mean, variances and components agree to ~1e-13 relative (measured); the
    tolerances allow 1000x that."""
    assert a.n_components == b.n_components
    np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.variances, a.variances, rtol=1e-10)
    from scipy.linalg import subspace_angles

    assert np.sin(subspace_angles(a.basis, b.basis)).max() < 1e-9
    # component by component, up to sign (distinct eigenvalues)
    dots = np.abs((a.basis * b.basis).sum(0))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    assert b.orthonormality_error() < 1e-12


@pytest.mark.parametrize(("n", "v", "batch", "block"), [
    (37, 120, 5, 11),   # Gram route; blocks not a multiple of batches (batches straddle)
    (37, 120, 64, 512),  # one block, one batch
    (30, 200, 1, 1),    # one shape at a time
    (60, 12, 7, 512),   # D = 36 <= N: the scatter route
])
def test_streaming_pca_equals_in_memory_pca(rng, n, v, batch, block):
    from headrecon import ShapeSource, fit_pca_stream

    x = _spread_data(rng, n, v)
    faces = np.array([[0, 1, 2]])
    src = ShapeSource.from_array(x, batch_size=batch)
    _assert_same_pca(fit_pca(x, faces), fit_pca_stream(src, faces, block_size=block))
    for kw in ({"n_components": 4}, {"variance_ratio": 0.9}):
        _assert_same_pca(fit_pca(x, faces, **kw), fit_pca_stream(src, faces, block_size=block,
                                                                 **kw))


def test_streaming_pca_recovers_a_known_rank(rng):
    """Samples of a rank-5 model: 5 modes, the model's subspace, the sample mean."""
    from headrecon import ShapeSource, fit_pca_stream

    m = random_model(rng).shape
    x = m.instance(rng.standard_normal((40, m.n_components)))
    built = fit_pca_stream(ShapeSource.from_array(x, batch_size=6), m.faces, block_size=9)
    assert built.n_components == m.n_components
    proj = built.basis @ (built.basis.T @ m.basis)
    assert np.abs(proj - m.basis).max() < 1e-9
    np.testing.assert_allclose(built.mean, x.mean(0), atol=1e-10)


def test_streaming_pca_reads_at_most_a_block_and_a_batch(rng):
    """The reader is never asked for more than ``batch_size`` shapes at once, and the
    shapes are read sum over blocks of (N - block start) times for the Gram matrix, plus N
    for the components: (N/block + 1)/2 + 1 passes, not N/batch."""
    from headrecon import ShapeSource, fit_pca_stream

    n, v, batch, block = 50, 80, 4, 16
    x = _spread_data(rng, n, v)
    asked = []

    def read(idx):
        asked.append(len(idx))
        return x[list(idx)]

    src = ShapeSource(items=tuple(range(n)), read=read, n_vertices=v, batch_size=batch)
    fit_pca_stream(src, np.array([[0, 1, 2]]), block_size=block)
    assert max(asked) == batch
    starts = range(0, n, block)
    assert sum(asked) == sum(n - lo for lo in starts) + n


def test_streaming_pca_progress_names_each_pass(rng):
    from headrecon import ShapeSource, fit_pca_stream

    x = _spread_data(rng, 20, 50)
    seen: dict[str, tuple[int, int]] = {}
    src = ShapeSource.from_array(x, batch_size=3,
                                 progress=lambda s, d, t: seen.__setitem__(s, (d, t)))
    fit_pca_stream(src, np.array([[0, 1, 2]]), block_size=8)
    assert seen == {"PCA Gram block 1/3": (20, 20), "PCA Gram block 2/3": (12, 12),
                    "PCA Gram block 3/3": (4, 4), "PCA components": (20, 20)}


def test_shape_source_names_the_bad_item(tmp_path):
    from headrecon import ShapeSource, fit_pca_stream

    x = np.zeros((4, 5, 3))
    x[2, 3, 1] = np.nan
    paths = [str(tmp_path / f"m{i}.ply") for i in range(4)]
    src = ShapeSource.from_loader(paths, lambda p: x[paths.index(p)], n_vertices=5,
                                  batch_size=2)
    with pytest.raises(NonFiniteError, match=r"m2\.ply: expected finite vertex positions, "
                       r"got NaN/inf at 1 vertices \(first: 3\)"):
        list(src.batches("pass"))
    src = ShapeSource.from_loader(paths, lambda p: np.zeros((4 if p.endswith("1.ply") else 5,
                                                            3)), n_vertices=5)
    with pytest.raises(ShapeMismatchError, match=r"m1\.ply: expected vertices of shape "
                       r"\(5, 3\), got \(4, 3\)"):
        list(src.batches("pass"))
    with pytest.raises(NonFiniteError, match=r"shapes\[2\]"):
        list(ShapeSource.from_array(x).batches("pass"))
    with pytest.raises(InvalidInputError, match="at least 2 shapes"):
        fit_pca_stream(ShapeSource.from_array(np.zeros((1, 5, 3))), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidInputError, match="batch_size"):
        ShapeSource.from_array(x, batch_size=0)
    with pytest.raises(InvalidInputError, match="block_size"):
        fit_pca_stream(ShapeSource.from_array(np.ones((3, 5, 3))), np.array([[0, 1, 2]]),
                       block_size=0)


def test_shape_source_transforms_compose(rng):
    from headrecon import ShapeSource

    x = rng.normal(size=(3, 6, 3))

    def rot():
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        return q * np.sign(np.linalg.det(q))

    r1, r2 = np.stack([rot() for _ in range(3)]), np.stack([rot() for _ in range(3)])
    s1, s2 = rng.uniform(0.5, 2, 3), rng.uniform(0.5, 2, 3)
    t1, t2 = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    src = ShapeSource.from_array(x, batch_size=2).transformed(r1, s1, t1).transformed(r2, s2, t2)
    got = np.concatenate([b for _, b in src.batches("pass")])
    once = s1[:, None, None] * np.einsum("nij,nvj->nvi", r1, x) + t1[:, None]
    want = s2[:, None, None] * np.einsum("nij,nvj->nvi", r2, once) + t2[:, None]
    np.testing.assert_allclose(got, want, atol=1e-12)
