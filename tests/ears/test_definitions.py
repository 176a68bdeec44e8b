"""Ear landmark definitions: names, FRL equivalents, and the ICT rule's placement."""

from __future__ import annotations

import numpy as np
import pytest

from headrecon.ears import (
    EAR_POINTS,
    FRL_EAR_INDICES,
    ear_names,
    ensure_ear_landmarks,
    ict_ear_landmarks,
    with_ear_landmarks,
)
from headrecon.ears.geometry import IBUG68_MIRROR, sagittal_mirror
from headrecon.errors import InvalidInputError
from headrecon.landmarks import IBUG68


def test_point_table():
    assert len(EAR_POINTS) == 20 and [p.number for p in EAR_POINTS] == list(range(1, 21))
    assert ear_names("left")[0] == "ear_left_01" and ear_names("right")[-1] == "ear_right_20"
    # FRL rows 109-124, 185-188: ten per ear, FRL's "left" (image left) = subject's right
    rows = set(FRL_EAR_INDICES["left"]) | set(FRL_EAR_INDICES["right"])
    assert rows == set(range(109, 125)) | set(range(185, 189))
    assert FRL_EAR_INDICES["right"][5] == 115 and FRL_EAR_INDICES["left"][5] == 120


def test_numbering_matches_the_synthetic_template():
    """ear_<side>_NN means the same point on ICT as on the synthetic default: the FRL
    equivalents (which the synthetic TOML maps by name) agree."""
    from headrecon.synthetic import frl_ear_mapping

    mapping = frl_ear_mapping()
    for side in ("left", "right"):
        for k, row in enumerate(FRL_EAR_INDICES[side]):
            assert mapping[row] == ear_names(side)[k]
    with pytest.raises(InvalidInputError):
        ear_names("middle")


def test_ibug_mirror_is_an_involution():
    m = np.asarray(IBUG68_MIRROR)
    assert sorted(m) == list(range(68)) and np.array_equal(m[m], np.arange(68))
    assert m[36] == 45 and m[0] == 16 and m[30] == 30 and m[48] == 54


@pytest.fixture(scope="module")
def ict(ict_model):
    return with_ear_landmarks(ict_model)


def test_ensure_ear_landmarks_adds_them_once(ict_model, ict):
    """A model without ear landmarks gets the ICT rule's; one that has them is returned
    itself (a native model saved with them keeps its own)."""
    assert ensure_ear_landmarks(ict) is ict
    keep = [n for n in ict_model.landmarks.names if not n.startswith("ear_")]
    from dataclasses import replace

    bare = replace(ict_model, landmarks=ict_model.landmarks.subset(keep))
    got = ensure_ear_landmarks(bare)
    assert got is not bare
    assert set(ear_names("left")) | set(ear_names("right")) <= set(got.landmarks.names)


def test_ict_ears_are_on_the_correct_sides_and_plausible(ict):
    v = ict.shape.mean
    ibug = ict.landmarks.subset(IBUG68).positions(v)
    eye_y, chin_y = ibug[[36, 45], 1].mean(), ibug[8, 1]
    ears_region = ict.region("ears")
    for side, sign in (("left", 1.0), ("right", -1.0)):
        e = ict.landmarks.subset(ear_names(side)).positions(v)
        # ICT's frame: +x is the subject's left (ibug37, subject's right eye, has x < 0)
        assert np.all(sign * e[:, 0] > 55), side
        # behind the face, between the chin and above the eyes
        assert np.all(e[:, 2] < ibug[0, 2]) and np.all(e[:, 1] > chin_y)
        assert np.all(e[:, 1] < eye_y + 0.5 * (eye_y - chin_y))
        top, lobe = e[5], e[9]
        assert 45 < top[1] - lobe[1] < 80  # an adult ear is ~55-70 mm tall
        # the root line (01-05) in front of the posterior helix rim (07-09)
        assert e[0:5, 2].mean() > e[6:9, 2].mean() + 10
        # the helix rim sticks out further than the root
        assert sign * e[6:9, 0].mean() > sign * e[0:5, 0].mean() + 5
        # the concha (15) is deeper than the tragus (12) and the antihelix (18, 19)
        assert sign * e[14, 0] < min(sign * e[11, 0], sign * e[17, 0], sign * e[18, 0])
        # every point lies on the io importer's ear region (an independent box rule) or
        # within 6 mm of it
        d = np.linalg.norm(e[:, None] - v[ears_region][None], axis=-1).min(1)
        assert d.max() < 6.0, (side, d.max())


def test_ict_ears_are_mirror_images(ict):
    """The ICT neutral head is near symmetric: the rule puts each left point at the
    mirror of its right partner within a few mm."""
    v = ict.shape.mean
    left = ict.landmarks.subset(ear_names("left")).positions(v)
    right = ict.landmarks.subset(ear_names("right")).positions(v)
    ibug = ict.landmarks.subset(IBUG68).positions(v)
    m = sagittal_mirror(ibug, np.asarray(IBUG68_MIRROR))
    d = np.linalg.norm(m.apply(left) - right, axis=1)
    # vertex landmarks on two independently meshed ears: a few mm (mesh spacing ~1-2 mm)
    assert np.median(d) < 2.5 and d.max() < 6.0, d.round(1)


def test_ict_rule_needs_ibug(ict_model):
    from dataclasses import replace

    from headrecon.landmarks import LandmarkSet

    with pytest.raises(InvalidInputError, match="ibug"):
        ict_ear_landmarks(replace(ict_model, landmarks=LandmarkSet.empty()))
