"""Closest points on a triangle surface, and transfer of per-vertex data between templates.

The closest point of a query to a triangle mesh is found exactly: a KD-tree over the face
centroids gives candidates, the exact point–triangle distance (Ericson, *Real-Time Collision
Detection*, 2005, Sec. 5.1.5, with barycentric output) decides. Exactness follows from a
bound: a face ``f`` with centroid ``c_f`` and radius ``r_f = max_k |v_k - c_f|`` cannot hold
a point closer to ``p`` than ``|p - c_f| - r_f``; with an upper bound ``d`` on the closest
distance (nearest vertex, a few nearest faces, or a hint), only faces with
``|p - c_f| <= d + r_f`` can win. Faces are bucketed by radius (a factor of three per bucket)
so that a few large triangles do not inflate the search radius of every query.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain

import numpy as np

from .._validate import as_array, check_faces
from ..errors import InvalidInputError, ShapeMismatchError
from ..mesh import Mesh

__all__ = [
    "ClosestPoints",
    "OpenBoundary",
    "SurfaceIndex",
    "closest_point_on_surface",
    "closest_points_on_triangles",
    "barycentric_interpolate",
    "transfer_vertex_data",
]

# Queries processed together; bounds the candidate-pair arrays to a few tens of MB.
_CHUNK = 4096


@dataclass(frozen=True, eq=False)
class ClosestPoints:
    """Closest surface points of a set of queries.

    Attributes:
        points: (P, 3) float64 closest points on the surface, mm.
        face_ids: (P,) int64 face of each closest point.
        barycentric: (P, 3) float64 weights of the face's three vertices (rows sum to 1;
            exact zeros when the point lies on an edge or a vertex).
        distances: (P,) float64 Euclidean distance query -> closest point, mm.
    """

    points: np.ndarray
    face_ids: np.ndarray
    barycentric: np.ndarray
    distances: np.ndarray

    def triangles(self, faces: np.ndarray) -> np.ndarray:
        """(P, 3) the vertex ids of each closest point's face."""
        return np.asarray(faces)[self.face_ids]


def closest_points_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point of ``p[i]`` on triangle ``(a[i], b[i], c[i])``, vectorised.

    Ericson (2005), Sec. 5.1.5 ("ClosestPtPointTriangle"): the query is classified into one
    of the seven Voronoi regions of the triangle (3 vertices, 3 edges, interior).

    Args:
        p, a, b, c: (P, 3) float64.

    Returns:
        ``(closest (P, 3), barycentric (P, 3))``; degenerate triangles are handled by the
        vertex/edge regions.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2

    bary = np.empty((len(p), 3))
    # Interior (lowest priority; every earlier region below overrides it).
    denom = va + vb + vc
    safe = np.where(np.abs(denom) > 0, denom, 1.0)
    v = vb / safe
    w = vc / safe
    bary[:, 0] = 1.0 - v - w
    bary[:, 1] = v
    bary[:, 2] = w

    def set_rows(mask: np.ndarray, b0, b1, b2) -> None:
        if mask.any():
            bary[mask, 0] = b0[mask] if isinstance(b0, np.ndarray) else b0
            bary[mask, 1] = b1[mask] if isinstance(b1, np.ndarray) else b1
            bary[mask, 2] = b2[mask] if isinstance(b2, np.ndarray) else b2

    with np.errstate(divide="ignore", invalid="ignore"):
        # Regions in reverse order of Ericson's early returns, so the first one wins.
        m_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        set_rows(m_bc, 0.0, 1.0 - w_bc, w_bc)
        m_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        w_ac = d2 / (d2 - d6)
        set_rows(m_ac, 1.0 - w_ac, 0.0, w_ac)
        m_c = (d6 >= 0) & (d5 <= d6)
        set_rows(m_c, 0.0, 0.0, 1.0)
        m_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v_ab = d1 / (d1 - d3)
        set_rows(m_ab, 1.0 - v_ab, v_ab, 0.0)
        m_b = (d3 >= 0) & (d4 <= d3)
        set_rows(m_b, 0.0, 1.0, 0.0)
        m_a = (d1 <= 0) & (d2 <= 0)
        set_rows(m_a, 1.0, 0.0, 0.0)
    # A fully degenerate triangle (all three points equal) can leave NaN: use vertex a.
    bad = ~np.isfinite(bary).all(1)
    if bad.any():
        bary[bad] = (1.0, 0.0, 0.0)
    q = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:3] * c
    return q, bary


class SurfaceIndex:
    """A reusable closest-point index over a triangle mesh.

    Build once per target surface (KD-trees over vertices and face centroids), then query
    many times — :func:`headrecon.registration.nricp` queries it every iteration.

    Args:
        vertices: (V, 3) float, mm.
        faces: (F, 3) int (F >= 1).
    """

    def __init__(self, vertices: object, faces: object) -> None:
        from scipy.spatial import cKDTree

        v = as_array(vertices, "vertices", shape=(None, 3))
        f = check_faces(faces, len(v))
        if len(f) == 0:
            raise InvalidInputError("faces: expected at least one triangle, got 0")
        self.vertices = v
        self.faces = f
        tri = v[f]  # (F, 3, 3)
        self._a, self._b, self._c = (np.ascontiguousarray(tri[:, k]) for k in range(3))
        centroids = tri.mean(1)
        radius = np.linalg.norm(tri - centroids[:, None], axis=2).max(1)
        self._centroids = centroids
        self._radius = radius
        used = np.unique(f)
        self._used_vertices = used
        self._vertex_tree = cKDTree(v[used])
        self._centroid_tree = cKDTree(centroids)
        # Buckets by radius: bucket k holds r in (r_max / 3^(k+1), r_max / 3^k].
        r_max = max(float(radius.max()), 1e-300)
        ratio = r_max / np.maximum(radius, r_max * 1e-12)
        level = np.floor(np.log(ratio) / np.log(3.0)).astype(np.int64)
        self._buckets = []
        for k in np.unique(level):
            ids = np.flatnonzero(level == k)
            self._buckets.append((ids, float(radius[ids].max()), cKDTree(centroids[ids])))

    @classmethod
    def from_mesh(cls, mesh: Mesh) -> SurfaceIndex:
        return cls(mesh.vertices, mesh.faces)

    def _pair_distances(self, q: np.ndarray, qi: np.ndarray, fi: np.ndarray):
        pts, bary = closest_points_on_triangles(q[qi], self._a[fi], self._b[fi], self._c[fi])
        d2 = ((q[qi] - pts) ** 2).sum(1)
        return d2, pts, bary

    def query(self, points: object, *, hint_faces: object | None = None) -> ClosestPoints:
        """Exact closest points on the surface.

        Args:
            points: (P, 3) queries, mm.
            hint_faces: optional (P,) face ids near each query's answer (e.g. last
                iteration's); they only tighten the search bound, never change the answer.

        Returns:
            :class:`ClosestPoints`.
        """
        q = as_array(points, "points", shape=(None, 3))
        hints = None
        if hint_faces is not None:
            hints = as_array(hint_faces, "hint_faces", shape=(len(q),), dtype=np.int64)
            if hints.size and (hints.min() < 0 or hints.max() >= len(self.faces)):
                raise InvalidInputError(f"hint_faces: expected ids in [0, {len(self.faces)})")
        n = len(q)
        out_p = np.empty((n, 3))
        out_f = np.empty(n, dtype=np.int64)
        out_b = np.empty((n, 3))
        out_d = np.empty(n)
        for start in range(0, n, _CHUNK):
            sl = slice(start, min(n, start + _CHUNK))
            h = None if hints is None else hints[sl]
            p_, f_, b_, d_ = self._query_chunk(q[sl], h)
            out_p[sl], out_f[sl], out_b[sl], out_d[sl] = p_, f_, b_, d_
        return ClosestPoints(out_p, out_f, out_b, out_d)

    def _query_chunk(self, q: np.ndarray, hints: np.ndarray | None):
        n = len(q)
        # Upper bound on the closest distance: nearest vertex, the 4 faces with nearest
        # centroids, and the hint face.
        d_vertex, _ = self._vertex_tree.query(q)
        k = min(4, len(self.faces))
        _, near = self._centroid_tree.query(q, k=k)
        near = near.reshape(n, k)
        qi = [np.repeat(np.arange(n), k)]
        fi = [near.ravel()]
        if hints is not None:
            qi.append(np.arange(n))
            fi.append(hints)
        qi0 = np.concatenate(qi)
        fi0 = np.concatenate(fi)
        d2_0, pts_0, bary_0 = self._pair_distances(q, qi0, fi0)
        best0 = np.full(n, np.inf)
        np.minimum.at(best0, qi0, d2_0)
        bound = np.minimum(np.sqrt(best0), d_vertex) * (1 + 1e-9) + 1e-12
        # Exact candidate set: every face whose bounding sphere reaches within the bound.
        qis, fis = [], []
        for ids, rmax, tree in self._buckets:
            lists = tree.query_ball_point(q, bound + rmax, return_sorted=False)
            lengths = np.fromiter(map(len, lists), dtype=np.int64, count=n)
            total = int(lengths.sum())
            if total == 0:
                continue
            flat = ids[np.fromiter(chain.from_iterable(lists), dtype=np.int64, count=total)]
            qq = np.repeat(np.arange(n), lengths)
            # Per-face bound |p - c_f| - r_f <= bound (the bucket used its largest r_f).
            gap = np.linalg.norm(q[qq] - self._centroids[flat], axis=1) - self._radius[flat]
            keep = gap <= bound[qq]
            qis.append(qq[keep])
            fis.append(flat[keep])
        qi_1 = np.concatenate(qis) if qis else np.zeros(0, np.int64)
        fi_1 = np.concatenate(fis) if fis else np.zeros(0, np.int64)
        d2_1, pts_1, bary_1 = self._pair_distances(q, qi_1, fi_1)
        qi_all = np.concatenate([qi0, qi_1])
        fi_all = np.concatenate([fi0, fi_1])
        d2 = np.concatenate([d2_0, d2_1])
        pts = np.concatenate([pts_0, pts_1])
        bary = np.concatenate([bary_0, bary_1])
        # Per query, the pair with the smallest distance (exact ties: the first found).
        best = np.full(n, np.inf)
        np.minimum.at(best, qi_all, d2)
        cand = np.flatnonzero(d2 <= best[qi_all])
        _, first = np.unique(qi_all[cand], return_index=True)
        pick = cand[first]
        if len(pick) != n:  # pragma: no cover - the k nearest faces are always candidates
            raise RuntimeError("closest point search lost a query")
        return pts[pick], fi_all[pick], bary[pick], np.sqrt(d2[pick])


def closest_point_on_surface(points: object, mesh: Mesh | SurfaceIndex) -> ClosestPoints:
    """Exact closest points of ``points`` (P, 3) on a triangle mesh, with barycentrics.

    Args:
        points: (P, 3) queries, mm.
        mesh: a :class:`~headrecon.Mesh`, or a prebuilt :class:`SurfaceIndex` for
            repeated queries against one surface.

    Returns:
        :class:`ClosestPoints` (points, face ids, barycentric weights, distances).

    Example:
        >>> cp = closest_point_on_surface(np.zeros((1, 3)), mesh)  # doctest: +SKIP
        >>> cp.barycentric @ ...  # weights of mesh.faces[cp.face_ids]  # doctest: +SKIP
    """
    index = mesh if isinstance(mesh, SurfaceIndex) else SurfaceIndex.from_mesh(mesh)
    return index.query(points)


def barycentric_interpolate(
    values: object, faces: object, face_ids: object, barycentric: object
) -> np.ndarray:
    """Interpolate per-vertex ``values`` (V, ...) at surface points.

    Args:
        values: (V, ...) per-vertex data of the mesh with triangle list ``faces``.
        faces: (F, 3).
        face_ids: (P,) face of each point.
        barycentric: (P, 3) weights.

    Returns:
        (P, ...) ``sum_k b_k values[faces[face_id, k]]``.
    """
    vals = np.asarray(values)
    f = check_faces(faces, len(vals))
    fid = as_array(face_ids, "face_ids", shape=(None,), dtype=np.int64)
    if fid.size and (fid.min() < 0 or fid.max() >= len(f)):
        raise InvalidInputError(f"face_ids: expected ids in [0, {len(f)})")
    b = as_array(barycentric, "barycentric", shape=(len(fid), 3))
    tri = f[fid]  # (P, 3)
    return np.einsum("pk,pk...->p...", b, vals[tri])


def transfer_vertex_data(
    values: object,
    source: Mesh,
    target_points: object,
    *,
    max_distance: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Carry per-vertex data from ``source`` to other points (another template's vertices).

    Each target point takes the barycentric interpolation of ``values`` at its closest
    point on the ``source`` surface. The two surfaces should already be registered (e.g.
    by :func:`headrecon.registration.nricp`).

    Args:
        values: (V_src, ...) per-vertex data on ``source`` (colours, basis rows, masks as
            floats, ...).
        source: the mesh the data lives on.
        target_points: (P, 3) points (the other template's vertices), mm, same frame.
        max_distance: optional; points farther than this from ``source`` are marked
            invalid (their rows are still filled from the closest point).

    Returns:
        ``(transferred (P, ...), valid (P,) bool)``.
    """
    vals = np.asarray(values)
    if vals.shape[:1] != (source.n_vertices,):
        raise ShapeMismatchError(
            f"values: expected leading dimension {source.n_vertices} (source vertices), "
            f"got shape {tuple(vals.shape)}"
        )
    cp = closest_point_on_surface(target_points, source)
    out = barycentric_interpolate(vals, source.faces, cp.face_ids, cp.barycentric)
    valid = np.ones(len(cp.distances), dtype=bool)
    if max_distance is not None:
        if not max_distance >= 0:
            raise InvalidInputError(f"max_distance: expected >= 0, got {max_distance}")
        valid = cp.distances <= max_distance
    return out, valid


@dataclass(frozen=True, eq=False)
class OpenBoundary:
    """The open boundary of a triangle mesh: its edges that belong to one triangle only.

    Closest points that land on it are where a target surface ends, not where it matches
    (NICP drops them, Amberg et al. 2007 Sec. 3.2; so does the completion of a partial face).

    Attributes:
        faces: (F, 3) int64 triangles.
        edge_keys: (E,) sorted keys ``a * V + b`` (a < b) of the boundary edges.
        vertices: (V,) bool, on a boundary edge.
    """

    faces: np.ndarray
    edge_keys: np.ndarray
    vertices: np.ndarray

    @classmethod
    def of(cls, faces: np.ndarray, n_vertices: int) -> OpenBoundary:
        f = np.asarray(faces, dtype=np.int64)
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        keys, counts = np.unique(e[:, 0] * n_vertices + e[:, 1], return_counts=True)
        bkeys = keys[counts == 1]
        verts = np.zeros(n_vertices, bool)
        verts[np.unique(np.concatenate([bkeys // n_vertices, bkeys % n_vertices]))] = True
        return cls(f, bkeys, verts)

    def contains(self, cp: ClosestPoints, tol: float = 1e-12) -> np.ndarray:
        """(N,) bool: each closest point lies on a boundary edge or vertex (a barycentric
        weight at or below ``tol`` counts as zero: the point is on the opposite edge)."""
        n = len(self.vertices)
        tri = self.faces[cp.face_ids]
        nz = cp.barycentric > tol
        count = nz.sum(1)
        out = np.zeros(len(tri), bool)
        one = count == 1
        if one.any():
            out[one] = self.vertices[tri[one][nz[one]]]
        two = count == 2
        if two.any() and len(self.edge_keys):
            pair = np.sort(tri[two][nz[two]].reshape(-1, 2), axis=1)
            out[two] = np.isin(pair[:, 0] * n + pair[:, 1], self.edge_keys)
        return out
