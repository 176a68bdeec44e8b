"""Observation noise of the regressor: estimators, and the shipped calibration's coverage
on held-out renders."""

import math

import numpy as np
import pytest

from headrecon.reconstruct.noise import (
    SIGMA_LEVELS,
    _level_scale,
    ball_radii,
    chi2_3_quantile,
    shrunk_covariance,
)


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


def test_ball_radii_of_isotropic_and_one_directional_errors(rng):
    """Isotropic σ²/3·I: the radii are √(q σ²/3) with the χ²₃ quantiles; all variance
    along one direction: the 1σ/2σ radii are 1σ and 2σ of that direction (χ²₁ quantiles
    1 and 4); a rotated copy has the same radii. Tolerance 3 % (4,096 fixed draws)."""
    iso = np.eye(3) * 9.0 / 3  # trace 9: std 3 mm
    line = np.diag([4.0, 0.0, 0.0])
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    r = ball_radii(np.stack([iso, line, q @ line @ q.T]))
    assert r.shape == (3, 2)
    np.testing.assert_allclose(r[0], [math.sqrt(chi2_3_quantile(p) * 3) for p in SIGMA_LEVELS],
                               rtol=0.03)
    np.testing.assert_allclose(r[1], [2.0, 4.0], rtol=0.03)
    np.testing.assert_allclose(r[2], r[1], rtol=1e-6)
    # Empirically: Gaussian errors of these covariances fall inside at the nominal rates.
    for c, rr in zip((iso, line), r[:2], strict=True):
        e = rng.multivariate_normal(np.zeros(3), c, size=20000)
        d = np.linalg.norm(e, axis=1)
        np.testing.assert_allclose([np.mean(d <= x) for x in rr], SIGMA_LEVELS, atol=0.015)
    with pytest.raises(Exception, match="expected \\(V, 3, 3\\)"):
        ball_radii(np.eye(3))


def test_level_scales_recover_a_gaussian_scale_and_meet_both_levels_on_heavy_tails(rng):
    q = [chi2_3_quantile(p) for p in SIGMA_LEVELS]
    # Gaussian errors with 2.5x the modelled variance: both levels find the scale.
    ratio = 2.5 * (rng.standard_normal((4000, 3)) ** 2).sum(1)
    for qq, p in zip(q, SIGMA_LEVELS, strict=True):
        assert _level_scale(ratio, qq, p) == pytest.approx(2.5, rel=0.06)
    # Heavy tails (a scale mixture: 20 % of the errors 3x larger): no single factor meets
    # both levels, one per level does, and the 2σ one is the larger.
    big = rng.random(4000) < 0.2
    ratio = (rng.standard_normal((4000, 3)) ** 2).sum(1) * np.where(big, 9.0, 1.0)
    g1, g2 = (_level_scale(ratio, qq, p) for qq, p in zip(q, SIGMA_LEVELS, strict=True))
    assert g2 > 1.3 * g1
    for qq, g, p in zip(q, (g1, g2), SIGMA_LEVELS, strict=True):
        assert abs(np.mean(ratio <= qq * g) - p) < 0.01
    assert np.mean(ratio <= q[0] * g2) > SIGMA_LEVELS[0] + 0.05  # g2 alone over-covers 1σ


@pytest.mark.slow
@pytest.mark.render
def test_shipped_calibration_covers_held_out_renders(landmark_cache):
    """The committed calibration of the synthetic default, on 30 renders of new people of
    its population (neither calibration nor evaluation heads): 3D Mahalanobis coverage of
    the true vertices within 20 points of 68.3 % (1σ) and 10 of 95.4 % (2σ), while the
    noise-free conditional covers almost nothing. A view's error is shared by its
    vertices, so the coverage is a binomial over views: its sd for 30 views is 8.5 points
    at 1σ and 3.8 at 2σ, and the bounds are 2.4 and 2.6 sd (the 5-point target is checked
    on 240 held-out views by benchmarks/regression_noise.py, docs/reconstruction.md). The
    12 views this test used before covered 84 % at 1σ with the calibrations of both
    2026-12-22 and 2026-12-23 — within their own sd of 13 points, outside its 10."""
    from headrecon.evaluation.reconstruction import HeadTestSet
    from headrecon.evaluation.testsets import synthetic_template_of
    from headrecon.io import resolve_model
    from headrecon.reconstruct import RegressorConfig, cached_regressor
    from headrecon.reconstruct.noise import coverage, observe_views, view_errors
    from headrecon.render import render_test_views
    from headrecon.rng import make_generator
    from headrecon.synthetic import default_models, get_template, sample_individuals

    model = resolve_model("synthetic-head", landmark_cache)
    reg = cached_regressor(model, RegressorConfig(), landmark_cache)
    assert reg.noise is not None, "the synthetic default's calibration should ship"
    assert reg.default_method == "noisy"
    d = default_models(landmark_cache)
    name, _ = synthetic_template_of(model)
    n = 30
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
    assert c["n_views"] >= 27
    assert abs(c["all"]["mahal_1sigma"] - 0.683) < 0.20, c
    assert abs(c["all"]["mahal_2sigma"] - 0.954) < 0.10, c
    e = view_errors(reg, obs, reg.noise.default)  # what coverage scores, per view
    assert len(e.rows) == c["n_views"] and e.dist.shape == (len(e.rows), reg.head.n_vertices)
    assert e.dist.mean() == pytest.approx(c["all"]["mean_mm"])
    free = reg.with_noise(None).predict(obs.truth[0][reg.face_ids],
                                        reg.ears.positions(obs.truth[0]))
    assert np.median(free.std_mm) < 0.5 * c["all"]["std_mm"]


def test_ict_facekit_calibration_ships_for_the_imported_model(ict_model, tmp_path):
    """`headrecon models import ict-facekit` adds the ear landmarks; the calibration shipped
    for that model (benchmarks/regression_noise.py --model ICT --write package) is found by
    its declared source id without any cache, fits its template, and its calibration
    views' own 1σ / 2σ coverage is within 5 points of 68.3 / 95.4 % in every region."""
    from headrecon.ears import with_ear_landmarks
    from headrecon.reconstruct import RegressorConfig
    from headrecon.reconstruct.noise import find_noise

    model = with_ear_landmarks(ict_model)
    noise, art = find_noise(model, RegressorConfig(), cache=tmp_path)
    assert art.shipped and art.source_id == model.info.source_id
    assert len(noise.residual_var) == model.n_vertices
    for name, per_region in noise.loo_coverage.items():
        assert {"face", "cranium", "ears", "neck"} <= set(per_region)
        for region, (c1, c2) in per_region.items():
            assert abs(c1 - SIGMA_LEVELS[0]) < 0.05 and abs(c2 - SIGMA_LEVELS[1]) < 0.05, (
                name, region, c1, c2)


def _shipped_default_calibration():
    """The shipped calibration of the synthetic head model, default landmarker's fits."""
    from dataclasses import replace

    from headrecon.artifacts import SHIPPED_ROOT, ArtifactStore
    from headrecon.reconstruct.noise import load_noise, noise_settings
    from headrecon.synthetic.default import DefaultConfig, default_source_id

    art = ArtifactStore(SHIPPED_ROOT, read_only=()).get(
        "noise", default_source_id(DefaultConfig(), "head"), noise_settings())
    assert art is not None, "the synthetic default's calibration should ship"
    return replace(load_noise(art.path), probe=None)  # stamped with its new model's


def test_a_calibration_is_found_only_for_its_detector(tmp_path):
    """A calibration is measured on one landmarker's detections and keyed by them: one of
    the attention mesh is kept beside the default one, and each detector finds its own."""
    from dataclasses import replace

    from headrecon.landmarks2d import LandmarkerConfig
    from headrecon.reconstruct import RegressorConfig
    from headrecon.reconstruct.noise import find_noise, store_noise
    from headrecon.synthetic import toy_model

    model, cfg = toy_model(), RegressorConfig()
    noise = _shipped_default_calibration()
    assert noise.detector == LandmarkerConfig().points_key
    att = LandmarkerConfig(model="attention").points_key
    assert find_noise(model, cfg, tmp_path) is None
    a = store_noise(replace(noise, source="default"), model, cfg, tmp_path)
    assert find_noise(model, cfg, tmp_path, detector=att) is None
    b = store_noise(replace(noise, detector=att, source="attention"), model, cfg, tmp_path)
    assert a.path != b.path and a.path.exists() and b.path.exists()
    assert find_noise(model, cfg, tmp_path)[0].source == "default"
    assert find_noise(model, cfg, tmp_path, detector=att)[0].source == "attention"
    # another regressor config has calibrations of its own
    assert find_noise(model, RegressorConfig(seed=1), tmp_path) is None


def test_fits_with_other_settings_have_a_calibration_of_their_own(tmp_path):
    """`--photometric` / `--set` fits are calibrated apart from the default fit: the key
    adds a digest of the settings that differ from FitConfig() (none: the plain points
    key), and the default fit's calibration is not used for them."""
    from dataclasses import replace

    from headrecon.fitting.config import RENDER_OVERRIDES, FitConfig
    from headrecon.landmarks2d import LandmarkerConfig
    from headrecon.reconstruct import RegressorConfig
    from headrecon.reconstruct.noise import find_noise, observation_key, store_noise
    from headrecon.synthetic import toy_model

    att = LandmarkerConfig(model="attention")
    assert observation_key() == LandmarkerConfig().points_key
    assert observation_key(att) == observation_key(att, FitConfig()) == att.points_key
    photo = observation_key(att, FitConfig(**RENDER_OVERRIDES))
    assert photo.startswith(att.points_key + "+fit-") and len(photo) == len(att.points_key) + 13
    assert photo == observation_key(att, FitConfig(**RENDER_OVERRIDES))     # stable
    assert photo != observation_key(att, FitConfig(**{**RENDER_OVERRIDES, "iterations": 100}))
    assert photo != observation_key(None, FitConfig(**RENDER_OVERRIDES))

    model, cfg = toy_model(), RegressorConfig()
    noise = _shipped_default_calibration()
    store_noise(replace(noise, detector=att.points_key, source="landmark fit"), model, cfg,
                tmp_path)
    assert find_noise(model, cfg, tmp_path, detector=photo) is None
    store_noise(replace(noise, detector=photo, source="photometric"), model, cfg, tmp_path)
    assert find_noise(model, cfg, tmp_path, detector=photo)[0].source == "photometric"
    assert find_noise(model, cfg, tmp_path, detector=att.points_key)[0].source == \
        "landmark fit"


def test_shipped_calibration_serves_the_synthetic_default_as_built_here(landmark_cache):
    """The synthetic default is built from code, and its float64 bytes (so its digest)
    depend on the CPU's SIMD kernels; the shipped calibration is found by the default's
    declared source id, its shape probe matches, its face+ear coordinates are this
    regressor's, and the regressor lists the artifacts it used."""
    from headrecon.io import resolve_model
    from headrecon.model import ShapeProbe
    from headrecon.reconstruct import RegressorConfig, cached_regressor
    from headrecon.reconstruct.noise import features_probe

    model = resolve_model("synthetic-head", landmark_cache)
    reg = cached_regressor(model, RegressorConfig(), landmark_cache)
    assert reg.noise is not None, "the synthetic default's calibration should ship"
    assert [a["kind"] for a in reg.artifacts] == ["regressor", "noise"]
    assert reg.artifacts[1]["source_id"] == model.info.source_id
    assert ShapeProbe.of(model, modes=True).matches(reg.noise.probe)
    np.testing.assert_allclose(features_probe(reg), reg.noise.features_probe, atol=1e-5)
    # the calibration of the attention mesh's fits ships too, and serves that landmarker
    from headrecon.landmarks2d import LandmarkerConfig

    att = LandmarkerConfig(model="attention").points_key
    rega = cached_regressor(model, RegressorConfig(), landmark_cache, detector=att)
    assert rega.noise is not None and rega.noise.detector == att
    assert reg.noise.detector == LandmarkerConfig().points_key != att
    np.testing.assert_allclose(features_probe(rega), rega.noise.features_probe, atol=1e-5)


def test_a_calibration_is_refused_for_a_regressor_with_other_components(landmark_cache):
    """``b`` and ``R`` are in the regressor's face+ear coordinates: with one component's
    sign flipped (what another eigen-solver may return) the calibration is refused."""
    from dataclasses import replace

    from headrecon.errors import InvalidInputError
    from headrecon.io import resolve_model
    from headrecon.pca import PCAModel
    from headrecon.reconstruct import RegressorConfig, cached_regressor

    reg = cached_regressor(resolve_model("synthetic-head", landmark_cache), RegressorConfig(),
                           landmark_cache)
    noise = reg.noise
    fe = reg.face_ear
    flipped = PCAModel(fe.mean, fe.basis * np.r_[1.0, -1.0, np.ones(fe.n_components - 2)],
                       fe.variances, fe.faces)
    with pytest.raises(InvalidInputError, match="another face\\+ear basis"):
        replace(reg, face_ear=flipped).with_noise(noise)
    reg.with_noise(None).with_noise(noise)  # the regressor's own basis: accepted


def test_a_calibration_of_another_shape_is_an_error_not_a_fallback(tmp_path):
    """The store is keyed by the declared source id; the calibration's recorded shape
    probe is checked on loading: a model that declares the id of another shape (a mode
    rescaled by 2 %) gets an error naming the file and the model, never a silent
    calibration."""
    from headrecon.artifacts import ArtifactError
    from headrecon.reconstruct import RegressorConfig
    from headrecon.reconstruct.noise import find_noise, store_noise
    from headrecon.synthetic import toy_model

    model, cfg = toy_model(), RegressorConfig()
    art = store_noise(_shipped_default_calibration(), model, cfg, tmp_path)
    assert find_noise(model, cfg, tmp_path)[1].key == art.key
    s = model.shape
    other = model.replace(shape=type(s)(s.mean, s.basis, s.variances * np.r_[1.02, np.ones(
        s.n_components - 1)], s.faces))
    assert other.info.source_id == model.info.source_id
    with pytest.raises(ArtifactError, match=f"{art.path}.*synthetic-toy"):
        find_noise(other, cfg, tmp_path)
