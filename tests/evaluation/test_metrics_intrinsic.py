import numpy as np
import pytest

from headrecon.evaluation import auc, ced, compactness, failure_rate, generalization, specificity
from headrecon.evaluation.metrics import ced_curve
from headrecon.pca import fit_pca

from ..helpers import random_model


def test_ced_on_hand_computed_values():
    e = np.array([0.0, 0.01, 0.02, 0.05, 0.2])
    np.testing.assert_allclose(ced(e, [0.0, 0.015, 0.05, 0.1, 1.0]), [0.2, 0.4, 0.8, 0.8, 1.0])
    assert failure_rate(e) == pytest.approx(0.2)


def test_auc_of_uniform_errors():
    # Errors uniform on [0, 0.21]: CED(t) = t / 0.21 on [0, 0.105], so the normalised area
    # is 0.25 and the failure rate 0.5. 200,001 samples make the empirical CED exact to 1e-5.
    e = np.linspace(0, 0.21, 200_001)
    assert auc(e) == pytest.approx(0.25, abs=1e-4)
    c = ced_curve(e)
    assert c.auc_fine == pytest.approx(0.25, abs=1e-4)
    assert c.failure_rate == pytest.approx(0.5, abs=1e-4)


def test_perfect_and_hopeless_reconstructions():
    assert auc(np.zeros(10)) == pytest.approx(1.0)
    assert ced_curve(np.zeros(10)).auc_fine == pytest.approx(1.0)
    assert auc(np.full(10, 1.0)) == 0.0
    assert failure_rate(np.full(10, 1.0)) == 1.0


def test_generalization_is_zero_for_shapes_in_span_and_decreases(rng):
    m = random_model(rng).shape
    x = m.instance(rng.standard_normal((10, m.n_components)))
    g, _ = generalization(m, x, range(m.n_components + 1))
    assert g[-1] < 1e-9
    assert np.all(np.diff(g) <= 1e-12)


def test_compactness_is_cumulative_ratio(rng):
    m = random_model(rng).shape
    c = compactness(m, [0, 1, m.n_components])
    assert c[0] == 0 and c[-1] == pytest.approx(1.0)
    assert c[1] == pytest.approx(m.variances[0] / m.variances.sum())


def test_specificity_matches_brute_force(rng, generator):
    m = random_model(rng).shape
    ref = m.instance(rng.standard_normal((40, m.n_components)))
    s, _ = specificity(m, ref, [3], n_samples=50, generator=generator, candidates=4)
    import torch

    from headrecon.rng import standard_normal

    c = standard_normal((50, m.n_components), torch.Generator().manual_seed(1234))[:, :3]
    samples = m.truncate(3).instance(c)
    brute = np.linalg.norm(samples[:, None] - ref[None], axis=-1).mean(-1).min(1).mean()
    assert s[0] == pytest.approx(brute, rel=1e-9)


def test_pca_of_samples_generalizes_better_with_more_components(rng, generator):
    m = random_model(rng).shape
    train = m.sample(300, generator)
    test = m.sample(30, generator)
    fitted = fit_pca(train, m.faces)
    g, _ = generalization(fitted, test, [1, 3, m.n_components])
    assert g[0] > g[1] > g[2]
    assert g[2] < 1e-6  # the test shapes lie in the span of the training shapes


def test_failed_reconstructions_count_as_infinite_errors():
    e = np.array([0.0, 0.0, np.inf, np.inf])
    c = ced_curve(e)
    assert c.failure_rate == pytest.approx(0.5)
    assert c.auc_simpson == pytest.approx(0.5) and c.auc_fine == pytest.approx(0.5)
    from headrecon.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="NaN"):
        ced_curve(np.array([0.0, np.nan]))
    with pytest.raises(InvalidInputError, match="non-negative"):
        ced_curve(np.array([-0.1]))
