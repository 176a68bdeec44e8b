"""Facial features painted on an untextured head (for renders a face detector can read)."""

import numpy as np

from headrecon.landmarks import IBUG68
from headrecon.render.skin import face_feature_colors, skin_colors
from headrecon.synthetic import get_template


def test_features_are_painted_where_the_landmarks_are_and_nowhere_else():
    t = get_template("test")
    v = t.mesh.vertices
    skin = skin_colors(len(v), np.array([0.8, 0.6, 0.5]))
    out = face_feature_colors(v, t.landmarks, skin)
    lm = t.landmarks.subset(IBUG68).positions(v)
    changed = np.abs(out - skin).sum(1) > 1e-6
    # Nothing behind the face changes; something near each eye, brow and the mouth does.
    assert not changed[v[:, 2] < lm[:, 2].mean() - 30].any()
    for ids in (range(36, 42), range(42, 48), range(17, 22), range(22, 27), range(48, 60)):
        c = lm[list(ids)].mean(0)
        near = np.linalg.norm(v - c, axis=1) < 6
        assert changed[near].any()
    # Irises are dark, lips redder than the skin around them.
    eye = lm[36:42].mean(0)
    i = np.argmin(np.linalg.norm(v - eye, axis=1))
    assert out[i].sum() < 0.5 * skin[i].sum()
    mouth = lm[[50, 51, 52]].mean(0)  # upper lip
    j = np.argmin(np.linalg.norm(v - mouth, axis=1))
    assert out[j, 0] / out[j, 1] > skin[j, 0] / skin[j, 1]
    assert np.all((out >= 0) & (out <= 1))
