"""Observation noise of the regressor: estimators, and the shipped calibration's coverage
on held-out renders."""

import math

import numpy as np
import pytest

from headrecon.reconstruct.noise import chi2_3_quantile, shrunk_covariance


def test_chi2_3_quantiles():
    # Tabulated: chi2(3) quantiles of 0.6827 and 0.9545 are 3.527 and 8.025.
    assert chi2_3_quantile(math.erf(1 / math.sqrt(2))) == pytest.approx(3.5267, abs=1e-3)
    assert chi2_3_quantile(math.erf(2 / math.sqrt(2))) == pytest.approx(8.0249, abs=1e-3)
    assert chi2_3_quantile(0.5) == pytest.approx(2.3660, abs=1e-3)


def test_shrunk_covariance_recovers_a_diagonal_and_keeps_strong_correlation(rng):
    d = np.array([4.0, 1.0, 0.25, 2.0, 1.0, 0.5])
    x = rng.standard_normal((60, 6)) * np.sqrt(d)
    c, lam = shrunk_covariance(x)
    assert lam > 0.5  # no true correlation: mostly shrunk
    np.testing.assert_allclose(np.diag(c), np.diag(np.cov(x.T)))
    assert np.abs(c[~np.eye(6, dtype=bool)]).max() < 0.3
    z = rng.standard_normal((500, 1))
    y = np.concatenate([z, z + 0.05 * rng.standard_normal((500, 1))], axis=1)
    c, lam = shrunk_covariance(y)
    assert lam < 0.05 and c[0, 1] == pytest.approx(1.0, abs=0.15)


@pytest.mark.slow
@pytest.mark.render
def test_shipped_calibration_covers_held_out_renders(landmark_cache):
    """The committed calibration of the synthetic default, on 12 renders of new people of
    its population (neither calibration nor evaluation heads): 3D Mahalanobis coverage of
    the true vertices within 10 points of 68.3 % (1σ) and 7 of 95.4 % (2σ) — wider than
    the 5-point target, for 12 views — while the noise-free conditional covers almost
    nothing."""
    from headrecon.evaluation.reconstruction import HeadTestSet
    from headrecon.evaluation.testsets import synthetic_template_of
    from headrecon.io import resolve_model
    from headrecon.reconstruct import RegressorConfig, cached_regressor
    from headrecon.reconstruct.noise import coverage, observe_views
    from headrecon.render import render_test_views
    from headrecon.rng import make_generator
    from headrecon.synthetic import default_models, get_template, sample_individuals

    model = resolve_model("synthetic-head", landmark_cache)
    reg = cached_regressor(model, RegressorConfig(), landmark_cache)
    assert reg.noise is not None, "the synthetic default's calibration should ship"
    assert reg.default_method == "noisy"
    d = default_models(landmark_cache)
    name, _ = synthetic_template_of(model)
    n = 12
    ind = sample_individuals(n, make_generator(15003))
    t = get_template("test")
    tests = HeadTestSet(
        meshes=tuple(d.population.mesh(ind.latents[i], "test", seed=int(ind.seeds[i]))
                     for i in range(n)),
        landmarks=t.landmarks, regions={}, names=tuple(map(str, range(n))), source="test")
    truth = np.stack([d.population.mesh(ind.latents[i], name, seed=int(ind.seeds[i])).vertices
                      for i in range(n)])
    views = render_test_views(tests, size=480, seed=15003)
    obs = observe_views(model, reg, views, truth, cache=landmark_cache)
    c = coverage(reg, obs, reg.noise.default, {})
    assert c["n_views"] >= 10
    assert abs(c["all"]["mahal_1sigma"] - 0.683) < 0.10, c
    assert abs(c["all"]["mahal_2sigma"] - 0.954) < 0.07, c
    free = reg.with_noise(None).predict(obs.truth[0][reg.face_ids],
                                        reg.ears.positions(obs.truth[0]))
    assert np.median(free.std_mm) < 0.5 * c["all"]["std_mm"]
