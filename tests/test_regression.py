import numpy as np
import pytest

from headrecon.regression import (
    ConditionalGaussian,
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
