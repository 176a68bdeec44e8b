"""``headrecon.io.landmark_files``: a user's landmark definitions onto a model's mean."""

from __future__ import annotations

import json

import numpy as np
import pytest

from headrecon.errors import FileFormatError
from headrecon.io.landmark_files import read_landmark_definitions, read_region_definitions
from headrecon.landmarks import IBUG68
from headrecon.mesh import Mesh


@pytest.fixture()
def mesh():
    # a 10 x 10 grid in the z = 0 plane, 1 mm apart
    x, y = np.meshgrid(np.arange(10.0), np.arange(10.0))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(100)], 1)
    f = []
    for i in range(9):
        for j in range(9):
            a = 10 * i + j
            f += [[a, a + 1, a + 10], [a + 1, a + 11, a + 10]]
    return Mesh(v, np.array(f))


def _points(n):
    rng = np.random.default_rng(0)
    return np.c_[rng.uniform(0.5, 8.5, (n, 2)), np.full(n, 0.3)]  # 0.3 mm off the plane


def test_pts_68_points_are_ibug_snapped_to_the_surface(mesh, tmp_path):
    p = _points(68)
    f = tmp_path / "a.pts"
    f.write_text("version: 1\nn_points: 68\n{\n" + "\n".join(f"{a} {b} {c}" for a, b, c in p)
                 + "\n}\n")
    lm = read_landmark_definitions(f, mesh)
    assert lm.names == IBUG68
    np.testing.assert_allclose(lm.positions(mesh.vertices), p * [1, 1, 0], atol=1e-9)


def test_ljson_and_flame_embedding_51_points_are_the_inner_ibug(mesh, tmp_path):
    p = _points(51)
    f = tmp_path / "a.ljson"
    f.write_text(json.dumps({"landmarks": {"points": p.tolist()}}))
    assert read_landmark_definitions(f, mesh).names == IBUG68[17:]
    emb = tmp_path / "flame_static_embedding.npz"
    np.savez(emb, lmk_face_idx=np.arange(51), lmk_b_coords=np.tile([0.2, 0.3, 0.5], (51, 1)))
    lm = read_landmark_definitions(emb, mesh)
    assert lm.names == IBUG68[17:]
    np.testing.assert_array_equal(lm.triangles, mesh.faces[:51])


def test_json_and_csv_take_ids_positions_and_barycentric_points(mesh, tmp_path):
    f = tmp_path / "a.json"
    f.write_text(json.dumps({"ibug31": 5, "ibug37": [2.0, 3.0, 1.0],
                             "ear_left_01": {"triangle": [0, 1, 10], "weights": [0.5, 0.25,
                                                                                 0.25]}}))
    lm = read_landmark_definitions(f, mesh)
    pos = lm.positions(mesh.vertices)
    np.testing.assert_allclose(pos, [[5, 0, 0], [2, 3, 0], [0.25, 0.25, 0]], atol=1e-9)
    c = tmp_path / "a.csv"
    c.write_text("name,a,b,c\nibug31,5\nibug37,2,3,1\near_left_01,0,1,10,0.5,0.25,0.25\n")
    np.testing.assert_allclose(read_landmark_definitions(c, mesh).positions(mesh.vertices),
                               pos, atol=1e-9)


def test_bad_files_say_what_was_expected(mesh, tmp_path):
    f = tmp_path / "a.pts"
    f.write_text("version: 1\nn_points: 3\n{\n0 0 0\n1 1 1\n2 2 2\n}\n")
    with pytest.raises(FileFormatError, match="expected 68, 51, 40 or 108"):
        read_landmark_definitions(f, mesh)
    j = tmp_path / "a.json"
    j.write_text(json.dumps({"ibug31": 1000}))
    with pytest.raises(FileFormatError, match=r"vertex ids in \[0, 100\)"):
        read_landmark_definitions(j, mesh)
    r = tmp_path / "r.json"
    r.write_text(json.dumps({"face": [1, 2, 300]}))
    with pytest.raises(FileFormatError, match="region 'face'"):
        read_region_definitions(r, 100)
