"""Synthetic raw scans: another topology, truth consistent with the pose, broken kinds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from headrecon.errors import InvalidInputError
from headrecon.registration import SurfaceIndex
from headrecon.synthetic import get_template, head_mesh, sample_individuals
from headrecon.synthetic.scans import (
    BROKEN_KINDS,
    ScanConfig,
    make_broken_scan,
    make_scan,
    random_rotation,
)

# no noise, holes, missing regions or clutter: every scan point lies on the head
CLEAN = ScanConfig(noise_mm=0.0, holes=(0, 0), hair_probability=0.0, chin_probability=0.0,
                   shoulders_probability=0.0, cap_probability=0.0)


@pytest.fixture(scope="module")
def heads():
    t = get_template("head")
    people = sample_individuals(2, torch.Generator().manual_seed(11))
    return t, [head_mesh(people.latents[i], t) for i in range(2)]


def _back(scan):
    tr = scan.truth
    return ((scan.vertices - tr.translation) @ tr.rotation) / tr.scale


def test_scan_is_another_topology_not_a_subset(heads):
    t, (h, _) = heads
    s = make_scan(h.vertices, h.faces, landmarks=t.landmarks, config=CLEAN,
                  generator=torch.Generator().manual_seed(0))
    assert s.n_vertices > 2 * h.n_vertices  # 2.5 mm sampling against ~6.6 mm edges
    from scipy.spatial import cKDTree

    d, _ = cKDTree(h.vertices).query(_back(s))
    # samples are new points on the surface: almost none coincides with a template vertex
    assert np.mean(d < 1e-6) < 0.01
    assert s.faces.max() < s.n_vertices and s.faces.shape[1] == 3


def test_truth_is_consistent_with_the_pose(heads):
    t, (h, _) = heads
    s = make_scan(h.vertices, h.faces, landmarks=t.landmarks, config=CLEAN,
                  generator=torch.Generator().manual_seed(1))
    tr = s.truth
    np.testing.assert_allclose(np.linalg.det(tr.rotation), 1.0, atol=1e-9)
    # the truth head is the input head under the scan's similarity
    np.testing.assert_allclose(tr.vertices, tr.scale * h.vertices @ tr.rotation.T
                               + tr.translation, atol=1e-9)
    # without noise every scan point lies on the truth surface (tolerance: float64 round-off)
    cp = SurfaceIndex(tr.vertices, h.faces).query(s.vertices)
    assert cp.distances.max() < 1e-6
    np.testing.assert_allclose(tr.landmarks, t.landmarks.positions(tr.vertices), atol=1e-9)
    # most of the template is seen by the six views of a clean scan
    assert tr.observed.mean() > 0.85


def test_missing_regions_noise_and_clutter(heads):
    t, (h, _) = heads
    cfg = ScanConfig(hair_probability=1.0, chin_probability=1.0, shoulders_probability=1.0,
                     cap_probability=0.0, noise_mm=0.3)
    s = make_scan(h.vertices, h.faces, landmarks=t.landmarks, config=cfg,
                  generator=torch.Generator().manual_seed(2))
    tr = s.truth
    top = h.vertices[:, 1] > h.vertices[:, 1].max() - 10.0
    assert not tr.observed[top].any()  # the crown is under hair
    cp = SurfaceIndex(tr.vertices, h.faces).query(s.vertices)
    d = cp.distances / tr.scale
    # shoulders: points far from the head; the head's points are within the noise
    assert (d > 20).mean() > 0.05
    assert 0.1 < np.median(d) < 0.5


def test_colors_are_carried_and_seeds_repeat(heads):
    t, (h, _) = heads
    colors = np.tile([0.8, 0.2, 0.1], (h.n_vertices, 1))
    a = make_scan(h.vertices, h.faces, colors=colors, config=CLEAN,
                  generator=torch.Generator().manual_seed(3))
    b = make_scan(h.vertices, h.faces, colors=colors, config=CLEAN,
                  generator=torch.Generator().manual_seed(3))
    np.testing.assert_allclose(a.colors, np.tile([0.8, 0.2, 0.1], (a.n_vertices, 1)),
                               atol=1e-9)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    c = make_scan(h.vertices, h.faces, colors=(colors * 255).astype(np.uint8), config=CLEAN,
                  generator=torch.Generator().manual_seed(4))
    assert c.colors.max() <= 1.0 and not np.array_equal(c.vertices, a.vertices)


@pytest.mark.parametrize("kind", BROKEN_KINDS)
def test_broken_scans(heads, kind):
    t, (h, other) = heads
    good = make_scan(h.vertices, h.faces, landmarks=t.landmarks, config=CLEAN,
                     generator=torch.Generator().manual_seed(5))
    s = make_broken_scan(kind, h.vertices, h.faces, landmarks=t.landmarks,
                         other=other.vertices, config=CLEAN,
                         generator=torch.Generator().manual_seed(5))
    assert s.truth.broken == kind
    assert s.truth.landmarks.shape == (len(t.landmarks), 3)
    back = _back(s)
    d = SurfaceIndex(h.vertices, h.faces).query(back).distances
    if kind == "half":
        assert 0.2 < s.truth.observed.mean() < 0.75
        assert s.truth.observed.mean() < good.truth.observed.mean() - 0.15
    elif kind == "fused":
        assert (d > 15).mean() > 0.2  # the second head
    elif kind == "wrong_object":
        assert not s.truth.observed.any() and np.median(d) > 3
    else:  # one view moved by 8-15 mm
        assert (d > 4).mean() > 0.05


def test_bad_input_is_named():
    with pytest.raises(InvalidInputError, match="pixel_mm"):
        ScanConfig(pixel_mm=0)
    with pytest.raises(InvalidInputError, match="kind"):
        make_broken_scan("melted", np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidInputError, match="colors"):
        make_scan(np.eye(3), np.array([[0, 1, 2]]), colors=np.zeros((2, 3)))


def test_random_rotation_is_a_rotation_within_the_angle():
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        r = random_rotation(30.0, g)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        angle = np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
        assert angle <= 30.0 + 1e-9
