"""Completing the head from a face mesh made elsewhere, on held-out synthetic heads with
known geometry: a face in another model's topology, a MediaPipe-topology mesh, a raw face
scan; units, pose and the kept face."""

import numpy as np
import pytest
import torch

from headrecon.errors import InvalidInputError
from headrecon.evaluation.reconstruction import head_errors
from headrecon.fitting.dense import dense_map_for
from headrecon.landmarks2d.maps import canonical_face_mesh
from headrecon.mesh import Mesh
from headrecon.reconstruct.complete import (
    CompleteConfig,
    complete_head,
    complete_head_iter,
    infer_units,
    mediapipe_landmarks,
    topology_landmarks,
)
from headrecon.registration import SurfaceIndex, procrustes
from headrecon.synthetic import default_models, get_template
from headrecon.synthetic.scans import ScanConfig, make_scan

HEADS = (0, 1, 2)
# a raw *face* scan: three frontal range views, nothing on the cranium
FACE_SCAN = ScanConfig(views=((-50.0, 0.0), (0.0, 10.0), (50.0, 0.0)), hair_probability=0.0,
                       shoulders_probability=0.0, cap_probability=0.0)


@pytest.fixture(scope="module")
def synth():
    return default_models()


@pytest.fixture(scope="module")
def model(synth):
    return synth.head_model


def _errors(synth, model, head, i, truth=None):
    """Mean per-vertex error, mm, of the evaluation protocol (similarity alignment, nearest
    surface point) against head ``i``'s exact geometry on the head template (the test
    template's 26k vertices score the same within a few per cent, at five times the
    time)."""
    truth = synth.test_head_mesh(i, "head") if truth is None else truth
    return head_errors(head, model.landmarks, truth, model.landmarks, icp_iterations=2).mm.mean()


def _mean_errors(synth, model):
    return np.mean([_errors(synth, model, model.template, i) for i in HEADS])


def _rotation(deg, axis):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _kept_on_input(res, vertices, faces):
    """Distance of the kept vertices to the input surface, in the input's mm."""
    v = np.asarray(vertices) * res.mm_per_unit
    return SurfaceIndex(v, faces).query(res.head.vertices[res.observed]).distances


def test_face_in_another_models_topology_beats_the_mean_head(synth, model):
    """A face in the dense face model's topology (another template, 13,618 vertices; the
    role of an eos fit in the Surrey topology): the completed head is closer to the truth
    than the mean head, and the kept face lies on the input."""
    errs = []
    for i in HEADS:
        face = synth.test_head_mesh(i, "face")
        lm = topology_landmarks(face.vertices, face.faces, synth.face_model)
        res = complete_head(model, face.vertices, face.faces, lm)
        assert res.units == "mm" and res.mm_per_unit == 1.0
        assert res.n_observed > 0.85 * res.n_region
        assert _kept_on_input(res, face.vertices, face.faces).max() < 1e-6
        errs.append(_errors(synth, model, res.head, i))
    # measured 1.19 mm against the mean head's 1.97 mm (heads 0-5)
    assert np.mean(errs) < 0.75 * _mean_errors(synth, model)


def test_mediapipe_topology_mesh_beats_the_mean_head(synth, model):
    """A 468-point MediaPipe-topology mesh sampled on the truth through the *face* model's
    dense map, paired with the head model's through its own: fewer, coarser points than
    any model's face, still a better head than the mean."""
    hm, fmap = dense_map_for(model), dense_map_for(synth.face_model)
    tri = canonical_face_mesh().faces
    errs = []
    for i in HEADS:
        mp = fmap.positions(synth.test_head_mesh(i, "face").vertices)
        lm, sp = mediapipe_landmarks(mp, hm)
        res = complete_head(model, mp, tri, lm, surface_points=sp)
        assert _kept_on_input(res, mp, tri).max() < 1e-6
        errs.append(_errors(synth, model, res.head, i))
    # measured 1.58 mm against 1.97 mm (heads 0-5)
    assert np.mean(errs) < 0.85 * _mean_errors(synth, model)


def test_mediapipe_without_a_dense_map_uses_the_inner_ibug_points():
    pts = canonical_face_mesh().vertices
    lm, sp = mediapipe_landmarks(pts)
    assert sp is None and sorted(lm) == [f"ibug{i:02d}" for i in range(18, 69)]
    with pytest.raises(InvalidInputError, match="468 or 478"):
        mediapipe_landmarks(pts[:400])


def test_raw_face_scan_with_landmarks_beats_the_mean_head(synth, model):
    """A raw synthetic face scan (another topology, noise 0.25 mm, holes, random pose and
    scale 0.9-1.1) with its true landmarks: the head in the scan's frame beats the mean
    head; the kept vertices are on the scan."""
    t = get_template("head")
    errs, base = [], []
    for i in HEADS:
        truth = synth.test_head_mesh(i, "head")
        s = make_scan(truth.vertices, truth.faces, landmarks=t.landmarks, config=FACE_SCAN,
                      generator=torch.Generator().manual_seed(i))
        lm = {n: p for n, p in zip(s.truth.landmark_names, s.truth.landmarks, strict=True)
              if n.startswith("ibug")}
        res = complete_head(model, s.vertices, s.faces, lm)
        assert _kept_on_input(res, s.vertices, s.faces).max() < 1e-6
        gt = Mesh(s.truth.vertices, truth.faces)
        errs.append(_errors(synth, model, res.head, i, gt))
        base.append(_errors(synth, model, model.template, i, gt))
        # in the scan's frame: the kept face is where the scan is, not in the model frame
        assert np.abs(res.head.vertices.mean(0) - s.truth.vertices.mean(0)).max() < 30
    assert np.mean(errs) < 0.75 * np.mean(base)


@pytest.mark.parametrize("unit,factor", [("cm", 0.1), ("m", 0.001)])
def test_units_are_recognised_and_the_head_comes_back_in_mm(synth, model, unit, factor):
    """The same face in cm or m, rotated and moved: the eye-corner distance says the
    unit, the head comes back in mm in the input's frame, the same head as from mm."""
    face = synth.test_head_mesh(0, "face")
    lm = topology_landmarks(face.vertices, face.faces, synth.face_model)
    ref = complete_head(model, face.vertices, face.faces, lm)
    r, t = _rotation(35.0, 1) @ _rotation(-20.0, 0), np.array([120.0, -40.0, 900.0])
    v = (face.vertices @ r.T + t) * factor
    lm2 = {n: (p @ r.T + t) * factor for n, p in lm.items()}
    res = complete_head(model, v, face.faces, lm2)
    assert res.units == unit and res.mm_per_unit == pytest.approx(1 / factor)
    back = (res.head.vertices - t) @ r  # into the first input's frame, mm
    # same problem up to a rigid motion: the same head within float rounding of the
    # closest-point queries
    np.testing.assert_allclose(back, ref.head.vertices, atol=1e-6)


def test_unknown_units_take_the_landmark_similarity(synth, model):
    """Pixel-like coordinates (x 3.7, y down): no unit fits, the similarity's scale is
    taken and said, and the head still beats the mean."""
    face = synth.test_head_mesh(1, "face")
    lm = topology_landmarks(face.vertices, face.faces, synth.face_model)
    r = _rotation(180.0, 0)  # image frame: y down, z into the screen
    v = 3.7 * face.vertices @ r.T + 300.0
    res = complete_head(model, v, face.faces, {n: 3.7 * p @ r.T + 300.0 for n, p in lm.items()})
    assert res.units == "unknown"
    assert res.mm_per_unit == pytest.approx(1 / 3.7, rel=0.08)
    assert _errors(synth, model, res.head, 1) < 0.8 * _errors(synth, model, model.template, 1)


def test_blend_weight_is_one_where_observed_and_fades_over_the_rim(synth, model):
    face = synth.test_head_mesh(2, "face")
    lm = topology_landmarks(face.vertices, face.faces, synth.face_model)
    res = complete_head(model, face.vertices, face.faces, lm)
    w = res.blend_weight
    assert (w[res.observed] == 1).all()
    assert (w[model.region("cranium")] < 1).all() and (w >= 0).all()
    rim = (w > 0) & (w < 1)
    assert rim.sum() > 20
    # the output leaves the posterior smoothly: the kept face's offsets shrink outward
    off = np.linalg.norm(res.head_model_frame.vertices - res.posterior_head.vertices, axis=1)
    far = w == 0
    assert off[far].max() < 0.5  # only the final pose refinement moves them


def test_rounds_are_an_iterator_of_states(synth, model):
    face = synth.test_head_mesh(0, "face")
    lm = topology_landmarks(face.vertices, face.faces, synth.face_model)
    gen = complete_head_iter(model, face.vertices, face.faces, lm,
                             config=CompleteConfig(iterations=3))
    states = []
    with pytest.raises(StopIteration) as stop:
        while True:
            states.append(next(gen))
    assert [s.iteration for s in states] == [0, 1, 2]
    assert states[-1].median_distance_mm <= states[0].median_distance_mm
    np.testing.assert_array_equal(stop.value.value.coefficients, states[-1].coefficients)


def test_a_sample_of_the_model_is_recovered(model):
    """The posterior of the model's own sample given its whole face, small noise: the
    head comes back, cranium included, but for the modes the face does not see (known
    answer of the conditional Gaussian)."""
    c = np.random.default_rng(3).standard_normal(model.shape.n_components) * 0.8
    head = model.shape.instance(c)
    face, _ = model.mesh(head).submesh(model.region("face"))
    pos = model.landmarks.positions(head)
    lm = {n: pos[i] for i, n in enumerate(model.landmarks.names) if n.startswith("ibug")}
    res = complete_head(model, face.vertices, face.faces, lm)
    # the face fixes the head only up to a rigid motion (the input's frame is its own):
    # compared after a rigid alignment of the whole head
    out = res.head.vertices
    err = np.linalg.norm(procrustes(out, head, scale=False).apply(out) - head, axis=1)
    mean = model.shape.mean
    err0 = np.linalg.norm(procrustes(mean, head, scale=False).apply(mean) - head, axis=1)
    # measured 2.6 mm against the mean's 9.3 mm: what remains are the modes the face
    # does not see (and the closest points' sliding)
    assert err.mean() < 0.35 * err0.mean()
    assert np.median(res.std_mm[model.region("face")]) < np.median(
        res.std_mm[model.region("cranium")])


def test_topology_and_config_are_checked(synth, model):
    face = synth.test_head_mesh(0, "face")
    with pytest.raises(InvalidInputError, match="vertices for"):
        topology_landmarks(face.vertices[:-1], face.faces[:10], synth.face_model)
    with pytest.raises(InvalidInputError, match="shared with the model"):
        complete_head(model, face.vertices, face.faces, {"ibug31": face.vertices[0]})
    with pytest.raises(InvalidInputError, match="noise_mm"):
        CompleteConfig(noise_mm=0.0)
    with pytest.raises(InvalidInputError, match="units"):
        CompleteConfig(units="inch")
    assert infer_units(95.0) == "mm" and infer_units(9.5) == "cm" and infer_units(0.095) == "m"
    assert infer_units(400.0) is None
