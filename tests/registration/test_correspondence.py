import numpy as np
import pytest

from headrecon import Mesh
from headrecon.errors import ShapeMismatchError
from headrecon.registration import (
    OpenBoundary,
    SurfaceIndex,
    barycentric_interpolate,
    closest_point_on_surface,
    closest_points_on_triangles,
    transfer_vertex_data,
)
from headrecon.registration.testing import face_patch, head_surface

from ..helpers import grid_faces


@pytest.fixture(scope="module")
def head_patch() -> Mesh:
    m = face_patch(4)
    return Mesh(head_surface(m.vertices), m.faces)


def test_point_triangle_regions_hand_computed():
    a = np.array([0.0, 0, 0])
    b = np.array([1.0, 0, 0])
    c = np.array([0.0, 1, 0])
    p = np.array([[0.2, 0.2, 1.0],    # interior, above the plane
                  [-1.0, -1.0, 0.0],  # vertex a
                  [2.0, -0.5, 0.0],   # vertex b
                  [0.5, -1.0, 0.0],   # edge ab
                  [1.0, 1.0, 0.0],    # edge bc
                  [-1.0, 0.5, 0.0]])  # edge ca
    q, w = closest_points_on_triangles(p, *(np.tile(x, (len(p), 1)) for x in (a, b, c)))
    want = np.array([[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0]])
    np.testing.assert_allclose(q, want, atol=1e-12)
    np.testing.assert_allclose(w.sum(1), 1.0)
    assert (w >= 0).all()


def test_closest_points_match_trimesh(head_patch, rng):
    trimesh = pytest.importorskip("trimesh")
    q = head_patch.vertices[rng.choice(head_patch.n_vertices, 800)]
    q = q + rng.normal(size=q.shape) * 6.0  # off the surface, both sides, past the border
    cp = closest_point_on_surface(q, head_patch)
    ref_p, ref_d, _ = trimesh.proximity.closest_point(head_patch.to_trimesh(), q)
    # Independent implementation: equal distances to float64 round-off. Face ids may
    # differ where the closest point is on a shared edge or vertex (ties), so compare
    # points and distances.
    np.testing.assert_allclose(cp.distances, ref_d, atol=1e-9)
    np.testing.assert_allclose(cp.points, ref_p, atol=1e-6)
    # Barycentric coordinates reproduce the points.
    rebuilt = barycentric_interpolate(head_patch.vertices, head_patch.faces, cp.face_ids,
                                      cp.barycentric)
    np.testing.assert_allclose(rebuilt, cp.points, atol=1e-9)
    assert (cp.barycentric >= -1e-12).all()


def test_hints_never_change_the_answer(head_patch, rng):
    index = SurfaceIndex.from_mesh(head_patch)
    q = head_patch.vertices + rng.normal(size=head_patch.vertices.shape) * 3.0
    exact = index.query(q)
    bad_hints = rng.integers(0, head_patch.n_faces, len(q))
    hinted = index.query(q, hint_faces=bad_hints)
    np.testing.assert_allclose(hinted.distances, exact.distances, atol=1e-12)


def test_points_on_the_surface_have_zero_distance(head_patch, rng):
    f = rng.integers(0, head_patch.n_faces, 300)
    w = rng.dirichlet(np.ones(3), 300)
    pts = barycentric_interpolate(head_patch.vertices, head_patch.faces, f, w)
    cp = closest_point_on_surface(pts, head_patch)
    assert cp.distances.max() < 1e-9
    np.testing.assert_allclose(cp.points, pts, atol=1e-9)


def test_transfer_vertex_data_reproduces_linear_fields(head_patch):
    # A linear function of position is reproduced exactly by barycentric interpolation on
    # points lying on the source surface (the vertices of a finer patch of the same
    # surface lie within the chordal error, ~0.1 mm here, of the coarse one).
    fine = face_patch(5)
    fine_v = head_surface(fine.vertices)
    coef = np.array([[0.3, -1.0], [2.0, 0.5], [-0.7, 0.1]])
    values = head_patch.vertices @ coef  # (V, 2)
    out, valid = transfer_vertex_data(values, head_patch, fine_v, max_distance=1.0)
    cp = closest_point_on_surface(fine_v, head_patch)
    np.testing.assert_allclose(out, cp.points @ coef, atol=1e-9)
    assert valid.mean() > 0.95
    with pytest.raises(ShapeMismatchError, match="values"):
        transfer_vertex_data(values[:-1], head_patch, fine_v)


def test_open_boundary_is_the_grid_rim_and_flags_closest_points_on_it():
    # a flat 5x5 grid in the z = 0 plane, 1 mm spacing: its rim is the 16 outer vertices
    ys, xs = np.mgrid[0:5, 0:5]
    mesh = Mesh(np.stack([xs.ravel(), ys.ravel(), np.zeros(25)], 1).astype(float),
                grid_faces(5, 5))
    boundary = OpenBoundary.of(mesh.faces, mesh.n_vertices)
    rim = (xs.ravel() % 4 == 0) | (ys.ravel() % 4 == 0)
    np.testing.assert_array_equal(boundary.vertices, rim)
    assert len(boundary.edge_keys) == 16
    # above the middle (interior), beyond an edge (lands on it), beyond a corner
    cp = closest_point_on_surface(np.array([[2.3, 2.6, 1.0], [2.5, -3.0, 0.0],
                                            [-1.0, -1.0, 0.0]]), mesh)
    np.testing.assert_array_equal(boundary.contains(cp), [False, True, True])
