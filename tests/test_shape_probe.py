"""ShapeProbe: a model's identity for derived data, read with a tolerance."""

import numpy as np

from headrecon.landmarks import LandmarkSet
from headrecon.model import PROBE_ATOL_MM, Model, ShapeProbe
from headrecon.pca import PCAModel


def _model(rng, n_vertices=300, n_modes=5) -> Model:
    mean = rng.normal(scale=50.0, size=(n_vertices, 3))
    q, _ = np.linalg.qr(rng.standard_normal((3 * n_vertices, n_modes)))
    faces = np.stack([np.arange(n_vertices - 2), np.arange(1, n_vertices - 1),
                      np.arange(2, n_vertices)], 1)
    lms = LandmarkSet(("a", "b"), np.array([[0, 1, 2], [5, 6, 7]]), np.full((2, 3), 1 / 3))
    return Model(PCAModel(mean, q, np.linspace(900.0, 100.0, n_modes), faces), landmarks=lms,
                 regions={"face": np.arange(40)})


def test_probe_matches_the_same_model_off_in_the_last_bits_and_nothing_else(rng):
    model = _model(rng)
    p = ShapeProbe.of(model, modes=True)
    s = model.shape
    ulp = model.replace(shape=PCAModel(s.mean * (1 + 1e-13), s.basis * (1 + 1e-13),
                                       s.variances, s.faces))
    assert ulp.digest() != model.digest()
    assert p.matches(ShapeProbe.of(ulp, modes=True))
    # a mode with its sign flipped: the same mean, another shape space
    flip = model.replace(shape=PCAModel(s.mean, s.basis * np.r_[1.0, -1.0, 1.0, 1.0, 1.0],
                                        s.variances, s.faces))
    assert not p.matches(ShapeProbe.of(flip, modes=True))
    assert ShapeProbe.of(model, modes=False).matches(ShapeProbe.of(flip, modes=False))
    # the mean moved by twice the tolerance
    moved = model.replace(shape=PCAModel(s.mean + 2 * PROBE_ATOL_MM, s.basis, s.variances,
                                         s.faces))
    assert not p.matches(ShapeProbe.of(moved, modes=True))
    # the same numbers on other regions: another structure
    other = model.replace(regions={"face": np.arange(41)})
    assert not p.matches(ShapeProbe.of(other, modes=True))
    assert not p.matches(None)


def test_probe_round_trips_through_arrays(rng):
    p = ShapeProbe.of(_model(rng), modes=True)
    q = ShapeProbe.from_arrays(p.to_arrays())
    assert q.structure == p.structure and np.array_equal(q.values, p.values)
    assert ShapeProbe.from_arrays({}) is None
