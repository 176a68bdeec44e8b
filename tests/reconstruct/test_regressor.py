"""The face+ear -> head regressor (paper Sec. 5) against synthetic ground truth."""

import numpy as np
import pytest
import torch

from headrecon.reconstruct import RegressorConfig, fit_regressor
from headrecon.synthetic import DefaultConfig, default_models

SMALL = DefaultConfig(n_head=80, n_face=50, n_test=8, head_components=40, face_components=20,
                      seed=11)


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return default_models(tmp_path_factory.mktemp("regressor-synth"), config=SMALL)


@pytest.fixture(scope="module")
def regressor(synth):
    return fit_regressor(synth.head_model, RegressorConfig(n_heads=2000),
                         torch.Generator().manual_seed(0))


def test_exact_for_heads_of_the_model(regressor, synth):
    """A head drawn from the head model is recovered from its face and ears: the model
    is linear, so the face+ear PCA sees every head mode that reaches the face or ears."""
    head = synth.head_model.shape
    c = np.random.default_rng(0).standard_normal(head.n_components)
    truth = head.instance(c)
    feats = regressor.features_of(truth)
    m = len(regressor.face_ids)
    for method in ("lstsq", "ridge", "gaussian"):
        pred = regressor.predict(feats[:m], feats[m:], method=method)
        err = np.linalg.norm(pred.vertices - truth, axis=1)
        # Modes invisible on the face and ears cannot be recovered; on this model they
        # carry little variance, and the errors stay far below the mean head's (~5 mm).
        assert err.mean() < 1.5, method


def test_predicts_held_out_people_better_than_the_mean(regressor, synth):
    head = synth.head_model
    cr = head.region("cranium")
    errs, base = [], []
    for i in range(len(synth.test_heads)):
        truth = synth.test_head_mesh(i, "head").vertices
        feats = regressor.features_of(truth)
        m = len(regressor.face_ids)
        pred = regressor.predict(feats[:m], feats[m:], method="gaussian")
        errs.append(np.linalg.norm(pred.vertices[cr] - truth[cr], axis=1).mean())
        base.append(np.linalg.norm(head.shape.mean[cr] - truth[cr], axis=1).mean())
    print(f"cranium error {np.mean(errs):.2f} mm vs mean head {np.mean(base):.2f} mm")
    assert np.mean(errs) < 0.6 * np.mean(base)


def test_uncertainty_is_largest_away_from_face_and_ears(regressor, synth):
    head = synth.head_model
    std = regressor.std_mm
    assert std[head.region("face_inner")].mean() < std[head.region("cranium")].mean()
    assert (std >= 0).all()


def test_input_shapes_are_checked(regressor):
    from headrecon import ShapeMismatchError

    with pytest.raises(ShapeMismatchError, match="face_vertices"):
        regressor.predict(np.zeros((3, 3)), np.zeros((len(regressor.ears), 3)))


def test_face_ear_pca_from_the_basis_matches_an_explicit_pca():
    """The regressor's K x K route to the face+ear PCA gives fit_pca's model."""
    from headrecon.pca import fit_pca
    from headrecon.reconstruct.regressor import _linear_sample_pca

    rng = np.random.default_rng(SEED)
    a = rng.standard_normal((3 * 40, 6)) * np.array([5.0, 4, 3, 2, 1, 0.5])
    mean = rng.standard_normal((40, 3))
    p = rng.standard_normal((300, 6))
    x = mean + (p @ a.T).reshape(300, 40, 3)
    ref = fit_pca(x, np.zeros((0, 3), np.int64), variance_ratio=0.999)
    got, coef = _linear_sample_pca(mean, a, p, 0.999)
    assert got.n_components == ref.n_components
    np.testing.assert_allclose(got.variances, ref.variances, rtol=1e-9)
    np.testing.assert_allclose(got.mean, ref.mean, atol=1e-10)
    np.testing.assert_allclose(np.abs(got.basis.T @ ref.basis), np.eye(ref.n_components),
                               atol=1e-8)
    np.testing.assert_allclose(np.abs(coef), np.abs(ref.coefficients(x)), atol=1e-8)


def _noise(regressor, scale_r: float, residual: float = 0.0):
    """A synthetic ObservationNoise with R = scale_r * I for every observation."""
    from headrecon.reconstruct.noise import OBSERVATIONS, ObservationNoise

    k = regressor.face_ear.n_components
    dims = {n: k * len(n.split("+")) for n in OBSERVATIONS}
    return ObservationNoise("digest", "key", k, {n: np.zeros(d) for n, d in dims.items()},
                            {n: scale_r * np.eye(d) for n, d in dims.items()},
                            np.full(regressor.head.n_vertices, residual),
                            {n: np.ones(regressor.head.n_vertices) for n in OBSERVATIONS},
                            "lifted+fitted", 10)


def test_noisy_method_spans_noise_free_to_prior(regressor, synth):
    head = synth.head_model.shape
    c = np.random.default_rng(1).standard_normal(head.n_components)
    feats = regressor.features_of(head.instance(c))
    m = len(regressor.face_ids)
    g = regressor.predict(feats[:m], feats[m:], method="gaussian")
    assert regressor.default_method == "gaussian"
    # R -> 0: the noise-free conditional Gaussian, coefficients and per-vertex std.
    small = regressor.with_noise(_noise(regressor, 1e-12))
    assert small.default_method == "noisy"
    for ears in ("lifted", "fitted"):
        p = small.predict(feats[:m], feats[m:], ears=ears, model_ear_points=feats[m:])
        np.testing.assert_allclose(p.coefficients, g.coefficients, atol=1e-5)
        np.testing.assert_allclose(p.std_mm, regressor.std_mm, rtol=1e-4, atol=1e-5)
    assert p.observation == "fitted"
    # Two observations of the same quantity (lifted and the model's ears).
    p = small.predict(feats[:m], feats[m:], model_ear_points=feats[m:])
    assert p.observation == "lifted+fitted"
    np.testing.assert_allclose(p.coefficients, g.coefficients, atol=1e-4)
    # R -> infinity: the prior (mean head, prior per-vertex std), whatever the input.
    big = regressor.with_noise(_noise(regressor, 1e12))
    p = big.predict(feats[:m], feats[m:], ears="fitted")
    np.testing.assert_allclose(p.coefficients, regressor.joint["mean_h"], atol=1e-6)
    prior = regressor.vertex_std(regressor.joint["hh"])
    np.testing.assert_allclose(p.std_mm, prior, rtol=1e-3)
    assert (prior > regressor.std_mm).all()
    # Moderate noise: shrunk towards the prior and more uncertain than noise-free.
    mid = regressor.with_noise(_noise(regressor, 1.0, residual=4.0))
    p = mid.predict(feats[:m], feats[m:], ears="fitted")
    assert np.linalg.norm(p.coefficients) < np.linalg.norm(g.coefficients)
    assert (p.std_mm > regressor.std_mm).all() and (p.std_mm >= 2.0).all()
    # The 1σ / 2σ ball radii of the same covariance: ordered, and within the bounds any
    # 3D Gaussian allows for its RMS (the std): 2σ between 1.63 σ (isotropic, √(8.02/3))
    # and 2 σ (one direction).
    r = p.radius_mm
    assert r.shape == (regressor.head.n_vertices, 2) and (r[:, 0] < r[:, 1]).all()
    assert (r[:, 1] > 1.55 * p.std_mm).all() and (r[:, 1] < 2.05 * p.std_mm).all()
    assert g.radius_mm is None


def test_noisy_method_needs_a_calibration(regressor):
    from headrecon import InvalidInputError

    m = len(regressor.face_ids)
    with pytest.raises(InvalidInputError, match="noise"):
        regressor.predict(np.zeros((m, 3)), np.zeros((len(regressor.ears), 3)), method="noisy")
    bad = _noise(regressor, 1.0)
    from dataclasses import replace

    with pytest.raises(InvalidInputError, match="features"):
        regressor.with_noise(replace(bad, n_features=bad.n_features + 1))


def test_regressor_and_noise_round_trip(regressor, synth, tmp_path):
    from headrecon.reconstruct import load_regressor, save_regressor
    from headrecon.reconstruct.noise import load_noise, save_noise

    save_regressor(regressor, tmp_path / "r.npz", model_digest=synth.head_model.digest())
    back = load_regressor(tmp_path / "r.npz", synth.head_model)
    for k, v in regressor.joint.items():
        np.testing.assert_array_equal(back.joint[k], v)
    from dataclasses import replace

    base = _noise(regressor, 2.0, residual=1.5)
    v = regressor.head.n_vertices
    n = replace(base, loo_coverage={"lifted": {"all": [0.7, 0.94], "neck": [0.66, 0.9]}},
                tail_scale={name: np.linspace(1.0, 1.3, v) for name in base.cov})
    n2 = load_noise(save_noise(n, tmp_path / "n.npz"))
    assert n2.default == n.default
    assert n2.loo_coverage == n.loo_coverage
    for name in n.cov:
        np.testing.assert_allclose(n2.variance_scale[name], n.variance_scale[name])
        np.testing.assert_allclose(n2.tail_scale[name], n.tail_scale[name], rtol=1e-6)
        np.testing.assert_array_equal(n2.cov[name], n.cov[name])
    np.testing.assert_allclose(n2.residual_var, n.residual_var, rtol=1e-6)
    # A file without the 2σ factors (written before them) reads as factor 1, and the 2σ
    # radius grows by the factor's root.
    old = load_noise(save_noise(base, tmp_path / "old.npz"))
    assert old.tail_scale == {}
    np.testing.assert_array_equal(old.tail("lifted"), np.ones(v))
    cov = np.tile(np.diag([1.0, 2.0, 3.0]), (v, 1, 1))
    r_old, r_new = old.total_radii("lifted", cov), n2.total_radii("lifted", cov)
    np.testing.assert_allclose(r_new[:, 0], r_old[:, 0])
    np.testing.assert_allclose(r_new[:, 1], r_old[:, 1] * np.sqrt(n.tail_scale["lifted"]),
                               rtol=1e-6)


SEED = 3


def test_noise_fitted_on_simulated_observations_is_calibrated(regressor):
    """Ground truth in the regressor's input space: observations ``f(p) + ε`` with a known
    bias and covariance, and heads with a known isotropic residual. The estimated bias is
    close to the truth, the default is the observation with the least noise, and on fresh
    views the 1σ / 2σ coverage (3D Mahalanobis) is within 7 / 4 points of 68.3 / 95.4 %."""
    from headrecon.reconstruct.noise import Observations, coverage, fit_noise

    rng = np.random.default_rng(SEED)
    k, kh = regressor.face_ear.n_components, regressor.head.n_components
    a = rng.standard_normal((k, k)) * 0.3
    r_lift = a @ a.T + 0.2 * np.eye(k)
    r_fit = 0.6 * np.eye(k)
    bias = rng.standard_normal(k) * 0.3

    def simulate(n):
        p = rng.standard_normal((n, kh))
        x = regressor.features_of(regressor.head.instance(p))
        f = regressor.face_ear.coefficients(x.reshape(n, -1, 3))
        yl = f + bias + rng.multivariate_normal(np.zeros(k), r_lift, n)
        yf = f + rng.multivariate_normal(np.zeros(k), r_fit, n)
        truth = regressor.head.instance(p) + 0.3 * rng.standard_normal(
            (n, regressor.head.n_vertices, 3))
        return Observations(yl, yf, p, truth, tuple(map(str, range(n))))

    cal = simulate(150)
    noise = fit_noise(regressor, cal, model_digest="d", regressor_key="k")
    assert np.abs(noise.bias["lifted"] - bias).max() < 0.35
    assert np.abs(noise.bias["fitted"]).max() < 0.3
    np.testing.assert_allclose(noise.residual_var.mean(), 3 * 0.3**2, rtol=0.05)
    assert noise.default in ("fitted", "lifted+fitted")
    # The calibration views' own (leave-one-out) coverage is recorded: near nominal, the
    # scale having been fitted on it.
    for name in ("lifted", "fitted", "lifted+fitted"):
        c1, c2 = noise.loo_coverage[name]["all"]
        assert abs(c1 - 0.683) < 0.05 and abs(c2 - 0.954) < 0.03, (name, c1, c2)
    reg = regressor.with_noise(noise)
    held = simulate(300)
    for name in ("lifted", "fitted", "lifted+fitted"):
        c = coverage(reg, held, name, {})["all"]
        # The vertices of one view share its error: the effective sample is the 150
        # calibration views, whose coverage has a sampling spread of a few points.
        assert abs(c["mahal_1sigma"] - 0.683) < 0.07, (name, c)
        assert abs(c["mahal_2sigma"] - 0.954) < 0.04, (name, c)
        # The written radii (the distance reading) cover as the Mahalanobis balls do.
        assert abs(c["ball_1sigma"] - 0.683) < 0.07, (name, c)
        assert abs(c["ball_2sigma"] - 0.954) < 0.04, (name, c)
