"""``headrecon.prepare`` / ``registration.transfer``: annotations carried onto models in
topologies never seen, against the truth kept aside by ``stand_in_model``."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.blendshapes import Blendshapes
from headrecon.landmarks import LandmarkSet
from headrecon.prepare import (
    PCA_EXPRESSION_BOUNDS,
    RIG_EXPRESSION_BOUNDS,
    PrepareConfig,
    expression_bounds,
    orient_model,
    prepare_model,
)
from headrecon.registration.testing import stand_in_model
from headrecon.registration.transfer import FrameError, axes_rotation, check_frame


@pytest.fixture(scope="module")
def reference():
    from headrecon.synthetic import default_models

    return default_models().head_model


@pytest.fixture(scope="module")
def stand_in(reference):
    # another topology (subdivided, 4x the vertices), shuffled, another mean (1.5 sd)
    # and a smooth 3 mm warp the reference's modes do not hold
    return stand_in_model(reference, seed=1, sample_sigma=1.5, warp_mm=3.0)


def _bare(model):
    return model.replace(landmarks=LandmarkSet.empty(), regions={})


def _errors(prepared, truth, names):
    mean = prepared.shape.mean
    got = prepared.landmarks.subset(names).positions(mean)
    want = truth.landmarks.subset(names).positions(mean)
    return np.linalg.norm(got - want, axis=1)


INNER = [f"ibug{i:02d}" for i in range(18, 69)]


def test_stand_in_keeps_the_surface_and_the_truth(reference, stand_in):
    assert stand_in.n_vertices > 3 * reference.n_vertices
    # the truth sits on the new mean where the original landmarks sit on the sample
    assert set(stand_in.landmarks.names) == set(reference.landmarks.names)
    assert set(stand_in.regions) == set(reference.regions)


def test_prepare_head_recovers_landmarks_and_regions(reference, stand_in):
    # ear points by transfer: the stand-in has the synthetic head's ears (the default,
    # the ear rule with the synthetic reference, is for real ears: 4.5 mm here)
    prepared = prepare_model(_bare(stand_in), reference,
                             config=PrepareConfig(ear_points="transfer"))
    m = prepared.model
    assert prepared.report["kind"] == "head"
    ears = [n for n in stand_in.landmarks.names if n.startswith("ear_")]
    e_inner, e_ears = _errors(m, stand_in, INNER), _errors(m, stand_in, ears)
    # the untransferred reference (its landmarks where they are on its own mean, in the
    # same frame) is this far off; the transfer must do far better
    base = np.linalg.norm(reference.landmarks.subset(INNER).positions(reference.shape.mean)
                          - stand_in.landmarks.subset(INNER).positions(m.shape.mean), axis=1)
    assert base.mean() > 4.0
    # tolerance: the 2.5 mm (inner iBUG) and 4 mm (ears); the reference fits its
    # own samples to ~0.3 mm, the 3 mm warp leaves more (measured 1.6 mm inner)
    assert e_inner.mean() < 2.5, e_inner.mean()
    assert e_ears.mean() < 4.0, e_ears.mean()
    for name in ("face", "face_inner", "cranium", "ears", "neck"):
        a, b = set(m.region(name).tolist()), set(stand_in.region(name).tolist())
        assert len(a & b) / len(a | b) > 0.7, name
    assert m.info.extra["prepared"]["reference"] == reference.info.name


def test_prepare_face_cut_gets_ibug_and_face_regions_only(reference, stand_in):
    face = stand_in.marginal(stand_in.region("face"), name="face-cut")
    prepared = prepare_model(_bare(face), reference)
    m = prepared.model
    assert prepared.report["kind"] == "face"
    assert not [n for n in m.landmarks.names if n.startswith("ear_")]
    assert set(m.regions) == {"face", "face_inner"}
    e = _errors(m, face, [n for n in INNER if n in m.landmarks])
    assert len(e) >= 48 and e.mean() < 2.5, e.mean()


def test_user_landmarks_and_regions_win(reference, stand_in):
    mine = LandmarkSet.from_vertex_ids({"ibug31": 7, "my_point": 11})
    prepared = prepare_model(_bare(stand_in), reference, landmarks=mine,
                             regions={"face": [1, 2, 3]},
                             config=PrepareConfig(transfer=_fast()))
    m = prepared.model
    assert m.landmarks.vertex_ids()[m.landmarks.index("ibug31")] == 7
    assert "my_point" in m.landmarks
    assert m.region("face").tolist() == [1, 2, 3]
    assert prepared.report["regions"]["face"]["source"] == "user"
    assert prepared.report["landmarks"]["ibug"] == {"user": 1, "transferred": 67}


def _fast():
    from headrecon.registration.nricp import NICPConfig
    from headrecon.registration.transfer import TransferConfig

    return TransferConfig(check_axes=False, model_fit_iterations=2, nicp=NICPConfig(
        stiffness=(50.0, 5.0), landmark_weights=(0.0, 0.0), max_iterations=3,
        initial_alignment="none"))


def test_frame_check_names_the_fix(reference, stand_in):
    ref_pts = reference.shape.mean
    cm = stand_in.template.with_vertices(stand_in.shape.mean / 10)
    with pytest.raises(FrameError, match="--scale 10"):
        check_frame(cm, ref_pts)
    # a file with +z up and -y forward (a common scanner frame)
    r = axes_rotation("+z", "-y")   # file -> headrecon
    turned = stand_in.template.with_vertices(stand_in.shape.mean @ r)  # headrecon -> file
    with pytest.raises(FrameError, match="--up=\\+z --forward=-y"):
        check_frame(turned, ref_pts)
    # and the options put it right
    fixed = orient_model(stand_in.replace(shape=stand_in.shape.transform(rotation=r.T)),
                         up="+z", forward="-y")
    np.testing.assert_allclose(fixed.shape.mean, stand_in.shape.mean, atol=1e-9)
    check_frame(fixed.template, ref_pts)


def test_expression_bounds_follow_the_kind_of_space(stand_in):
    rng = np.random.default_rng(0)
    n = stand_in.n_vertices
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, 4)))
    pca = stand_in.replace(expressions=Blendshapes(tuple("abcd"),
                                                   (q.T * 5).reshape(4, n, 3)))
    assert expression_bounds(pca)[0] == PCA_EXPRESSION_BOUNDS
    base = rng.normal(size=(n, 3))
    rig = stand_in.replace(expressions=Blendshapes(("smile_L", "smile_R"),
                                                   np.stack([base, base + 0.1])))
    assert expression_bounds(rig)[0] == RIG_EXPRESSION_BOUNDS
    assert expression_bounds(stand_in)[0] is None


def test_fit_takes_the_bounds_the_prepared_model_declares(stand_in):
    import argparse

    from headrecon.cli.fit import fit_config

    args = argparse.Namespace(iterations=None, photometric_weight=None, focal=None,
                              no_contour=False, set=[])
    assert fit_config(args).expression_bounds == "model"           # FitConfig's default
    assert fit_config(args, stand_in).expression_bounds == (0.0, 1.0)   # none declared
    m = stand_in.replace(info=stand_in.info.__class__(extra={"expression_bounds": [-3, 3]}))
    assert fit_config(args, m).expression_bounds == (-3.0, 3.0)
    args.set = ["expression_bounds=-1:1"]                           # --set still wins
    assert fit_config(args, m).expression_bounds == (-1.0, 1.0)


def test_stand_in_carries_expressions_through_the_remeshing_when_asked():
    from headrecon.blendshapes import Blendshapes
    from headrecon.registration.testing import stand_in_model
    from headrecon.synthetic import default_models

    head = default_models().head_model
    rng = np.random.default_rng(1)
    off = rng.normal(size=(2, head.n_vertices, 3))
    m = head.replace(expressions=Blendshapes(("a", "b"), off))
    plain = stand_in_model(m, seed=7, n_components=5)
    assert plain.expressions is None
    s = stand_in_model(m, seed=7, n_components=5, expressions=True)
    assert s.expressions.names == ("a", "b")
    # a landmark's position moves with the expression as on the original surface
    lm = m.landmarks.subset(["ibug31"])
    moved = lm.positions(m.expressions.apply(m.shape.mean, [1.0, 0.0])) - \
        lm.positions(m.shape.mean)
    lm_s = s.landmarks.subset(["ibug31"])
    moved_s = lm_s.positions(s.expressions.apply(s.shape.mean, [1.0, 0.0])) - \
        lm_s.positions(s.shape.mean)
    np.testing.assert_allclose(moved_s, moved, atol=1e-9)
