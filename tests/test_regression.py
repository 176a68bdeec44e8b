import numpy as np
import pytest

from headrecon.regression import (
    ConditionalGaussian,
    condition_gaussian,
    fit_floored_gaussian,
    fit_least_squares,
    fit_ridge,
    fit_ridge_cv,
)


def test_least_squares_is_the_papers_normal_equation(rng):
    cf = rng.standard_normal((5, 200))  # paper layout: columns are samples
    w_true = rng.standard_normal((7, 5))
    ch = w_true @ cf
    fitted = fit_least_squares(cf.T, ch.T)
    paper = ch @ cf.T @ np.linalg.inv(cf @ cf.T)  # Eq. 6
    np.testing.assert_allclose(fitted.weight, paper, atol=1e-10)
    np.testing.assert_allclose(fitted.weight, w_true, atol=1e-10)


def test_ridge_zero_is_least_squares_and_shrinks(rng):
    x = rng.standard_normal((100, 4))
    y = x @ rng.standard_normal((4, 3))
    np.testing.assert_allclose(fit_ridge(x, y, 0).weight, fit_least_squares(x, y).weight)
    assert np.linalg.norm(fit_ridge(x, y, 100).weight) < np.linalg.norm(fit_ridge(x, y, 0).weight)


def test_ridge_cv_prefers_strong_ridge_for_pure_noise(rng, generator):
    x = rng.standard_normal((60, 30))
    y = rng.standard_normal((60, 5))  # unrelated to x
    cv = fit_ridge_cv(x, y, generator=generator)
    assert cv.ridge >= np.median(cv.alphas)
    # and a small one when y is an exact linear function of x
    y2 = x @ rng.standard_normal((30, 5))
    cv2 = fit_ridge_cv(x, y2, generator=generator)
    assert cv2.ridge <= np.median(cv2.alphas)


def test_floored_gaussian_is_least_squares_where_inputs_vary_beyond_the_floor(rng):
    # strong inputs (variance ≫ floor) and a noise-free linear target: the floored
    # covariance equals the sample one, so the map is the least-squares one.
    x = 5.0 * rng.standard_normal((400, 6)) + 2.0
    y = x @ rng.standard_normal((6, 4)) + 1.0
    got = fit_floored_gaussian(x, y, floor=1.0)
    ref = fit_least_squares(x, y, intercept=True)
    np.testing.assert_allclose(got.weight, ref.weight, atol=1e-9)
    np.testing.assert_allclose(got.bias, ref.bias, atol=1e-8)


def test_floored_gaussian_is_the_mmse_map_of_inputs_with_prior_noise(rng):
    # y ~ N(0, I_2); x = A y exactly in training, where A makes one direction of x weak
    # (variance 0.01). Under use, x = A y + e with Cov(x) = I (the prior): the MMSE map
    # is Σ_yx Σ_x⁻¹ = Aᵀ (floored Σ_x = I in both directions, as A Aᵀ ≤ I).
    A = np.array([[0.9, 0.0], [0.0, 0.1]])
    y = rng.standard_normal((20000, 2))
    x = y @ A.T
    g = fit_floored_gaussian(x, y, floor=1.0, intercept=False)
    np.testing.assert_allclose(g.weight, A.T, atol=0.02)
    # least squares inverts the weak direction ×10; on inputs with prior variance its
    # predictions blow up, the floored map's do not, and its error there is smaller.
    ls = fit_least_squares(x, y)
    np.testing.assert_allclose(ls.weight, np.linalg.inv(A), atol=1e-9)
    y_new = rng.standard_normal((20000, 2))
    x_new = y_new @ A.T + rng.standard_normal((20000, 2)) * np.sqrt(1 - np.diag(A) ** 2)
    err_g = ((g(x_new) - y_new) ** 2).mean()
    err_ls = ((ls(x_new) - y_new) ** 2).mean()
    assert err_g < 1.0 < err_ls


def test_floored_gaussian_rejects_a_bad_floor(rng):
    with pytest.raises(Exception, match="floor"):
        fit_floored_gaussian(rng.standard_normal((10, 2)), rng.standard_normal((10, 1)),
                             floor=0.0)


def test_conditional_gaussian_recovers_known_joint(rng):
    # y = A x + noise with known noise covariance
    a = rng.standard_normal((3, 2))
    noise_cov = np.diag([0.5, 0.2, 0.1])
    n = 200_000
    x = rng.standard_normal((n, 2))
    y = x @ a.T + rng.multivariate_normal(np.zeros(3), noise_cov, n) + 1.0
    cg = ConditionalGaussian.fit(x, y)
    # Sampling error of a covariance entry ~ 1/sqrt(n) ~ 0.002; 0.01 is ~5 sigma.
    np.testing.assert_allclose(cg.regression.weight, a, atol=0.01)
    np.testing.assert_allclose(cg.regression.bias, 1.0, atol=0.01)
    np.testing.assert_allclose(cg.cov_y, noise_cov, atol=0.01)
    assert cg(np.zeros(2)) == pytest.approx(np.ones(3), abs=0.01)


def _joint(rng, dh=3, dy=4):
    """A known joint Gaussian of (h, y*) with y* = A h + b (noise-free), h ~ N(m, S)."""
    a = rng.standard_normal((dy, dh))
    m = rng.standard_normal(dh)
    l = rng.standard_normal((dh, dh))
    s = l @ l.T + np.eye(dh)
    return a, m, s, {"mean_h": m, "mean_y": a @ m + 1.0, "cov_hh": s, "cov_hy": s @ a.T,
                     "cov_yy": a @ s @ a.T}


def test_noisy_conditional_equals_the_analytic_posterior(rng):
    # h ~ N(m, S), y = A h + 1 + e, e ~ N(0, R): the posterior of Bayesian linear regression
    # in information form, P = S^-1 + A^T R^-1 A, mean = P^-1 (S^-1 m + A^T R^-1 (y - 1)).
    a, m, s, j = _joint(rng)
    q = rng.standard_normal((4, 4))
    r = q @ q.T + 0.5 * np.eye(4)
    y = rng.standard_normal(4)
    mean, cov = condition_gaussian(j["mean_h"], j["mean_y"], j["cov_hh"], j["cov_hy"],
                                   j["cov_yy"], y, r, jitter=0.0)
    ri, si = np.linalg.inv(r), np.linalg.inv(s)
    p = si + a.T @ ri @ a
    np.testing.assert_allclose(cov, np.linalg.inv(p), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mean, np.linalg.solve(p, si @ m + a.T @ ri @ (y - 1.0)),
                               rtol=1e-9, atol=1e-12)
    # Batched observations give the same rows.
    mb, _ = condition_gaussian(j["mean_h"], j["mean_y"], j["cov_hh"], j["cov_hy"],
                               j["cov_yy"], np.stack([y, y]), r, jitter=0.0)
    np.testing.assert_allclose(mb, [mean, mean], rtol=1e-12)


def test_noisy_conditional_tends_to_the_prior_and_to_the_noise_free_map(rng):
    a, m, s, j = _joint(rng, dh=5, dy=3)
    args = (j["mean_h"], j["mean_y"], j["cov_hh"], j["cov_hy"], j["cov_yy"])
    y = rng.standard_normal(3)
    mean, cov = condition_gaussian(*args, y, 1e12 * np.eye(3))
    np.testing.assert_allclose(mean, m, atol=1e-8)
    np.testing.assert_allclose(cov, s, atol=1e-8)
    # R -> 0: the noise-free conditional, as ConditionalGaussian fits it from samples.
    n = 400_000
    h = rng.multivariate_normal(m, s, n)
    ys = h @ a.T + 1.0
    cg = ConditionalGaussian.fit(ys, h)
    m0, c0 = condition_gaussian(*args, y, 1e-10 * np.eye(3))
    np.testing.assert_allclose(m0, cg(y), atol=0.02)
    np.testing.assert_allclose(c0, cg.cov_y, atol=0.02)
    # Exactly: noise=None is the plain conditional.
    mn, cn = condition_gaussian(*args, y, None)
    np.testing.assert_allclose(mn, m0, atol=1e-6)
    np.testing.assert_allclose(cn, c0, atol=1e-6)


def test_noisy_conditional_checks_shapes(rng):
    from headrecon import ShapeMismatchError

    _, _, _, j = _joint(rng)
    args = (j["mean_h"], j["mean_y"], j["cov_hh"], j["cov_hy"], j["cov_yy"])
    with pytest.raises(ShapeMismatchError, match="noise"):
        condition_gaussian(*args, np.zeros(4), np.eye(3))
    with pytest.raises(ShapeMismatchError, match="y"):
        condition_gaussian(*args, np.zeros(5))
