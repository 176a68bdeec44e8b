"""Synthetic registration problems with known ground truth (no third-party data).

An open head-shaped patch (an icosphere mapped to an ellipsoid with a nose bump) and a
different, finer meshing of the same surface under a known smooth non-rigid displacement
and a similarity: the ground-truth problem of the NICP tests and of
``benchmarks/nricp.py``. numpy only; units mm.
"""

from __future__ import annotations

import numpy as np

from ..mesh import Mesh
from .procrustes import SimilarityTransform

__all__ = [
    "icosphere",
    "head_surface",
    "face_patch",
    "deformation",
    "known_similarity",
    "farthest_points",
    "registration_problem",
]


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere by midpoint subdivision (numpy only), vertices (V, 3), faces (F, 3)."""
    t = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    for _ in range(subdivisions):
        e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = v[uniq].mean(1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(v) + inv.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
        v = np.vstack([v, mid])
        a, b, c = f.T
        ab, bc, ca = m.T
        f = np.concatenate([np.stack([a, ab, ca], 1), np.stack([b, bc, ab], 1),
                            np.stack([c, ca, bc], 1), np.stack([ab, bc, ca], 1)])
    return v, f


def head_surface(p: np.ndarray) -> np.ndarray:
    """Map unit-sphere points to a head-like surface (mm): ellipsoid with a nose bump."""
    radii = np.array([75.0, 95.0, 85.0])
    x = p * radii
    # A nose: a Gaussian bump along +z.
    bump = 25.0 * np.exp(-(((p[:, 0]) ** 2 + (p[:, 1] + 0.05) ** 2) / 0.02)) * (p[:, 2] > 0)
    return x + bump[:, None] * p


def face_patch(subdivisions: int, cut_z: float = -0.2) -> Mesh:
    """The front of the head surface (sphere points with z > cut_z): an open mesh."""
    v, f = icosphere(subdivisions)
    keep = v[:, 2] > cut_z
    sub_v = np.flatnonzero(keep)
    lookup = np.full(len(v), -1)
    lookup[sub_v] = np.arange(len(sub_v))
    ff = lookup[f]
    ff = ff[(ff >= 0).all(1)]
    return Mesh(v[sub_v], ff)  # still on the unit sphere: map with head_surface


def deformation(x: np.ndarray) -> np.ndarray:
    """A smooth, known, non-rigid displacement field (mm) of head-scale points (mm)."""
    s = x / 100.0
    d = np.stack(
        [
            6.0 * np.sin(1.3 * s[:, 1] + 0.4) * np.cos(0.9 * s[:, 2]),
            5.0 * np.sin(1.1 * s[:, 0] - 0.3) + 3.0 * s[:, 2] ** 2,
            7.0 * np.cos(1.2 * s[:, 0]) * np.sin(1.0 * s[:, 1] + 0.2) - 3.0,
        ],
        axis=1,
    )
    return x + d


def known_similarity() -> SimilarityTransform:
    ang = np.deg2rad(18.0)
    axis = np.array([0.3, 1.0, 0.2])
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k
    return SimilarityTransform(r, np.array([12.0, -30.0, 45.0]), 1.08)


def farthest_points(x: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """k well-spread vertex ids by farthest-point sampling."""
    ids = [start]
    d = np.linalg.norm(x - x[start], axis=1)
    for _ in range(k - 1):
        j = int(d.argmax())
        ids.append(j)
        d = np.minimum(d, np.linalg.norm(x - x[j], axis=1))
    return np.array(ids)


def registration_problem(source_subdiv: int = 4, target_subdiv: int = 5, n_landmarks: int = 30):
    """Source face patch, target = similarity ∘ deformation of a finer patch.

    Returns:
        dict with ``source`` (Mesh), ``target`` (Mesh), ``truth`` (V, 3) where each source
        vertex must land, ``source_landmarks`` (L,) ids, ``target_landmarks`` (L, 3).
    """
    src_sphere = face_patch(source_subdiv)
    tgt_sphere = face_patch(target_subdiv, cut_z=-0.1)  # target covers less: boundary
    t = known_similarity()
    src = head_surface(src_sphere.vertices)
    truth = t.apply(deformation(src))
    tgt = t.apply(deformation(head_surface(tgt_sphere.vertices)))
    lm = farthest_points(src, n_landmarks)
    # Landmarks only where the target exists.
    lm = lm[src_sphere.vertices[lm, 2] > 0.0]
    return {
        "source": Mesh(src, src_sphere.faces),
        "target": Mesh(tgt, tgt_sphere.faces),
        "truth": truth,
        "source_landmarks": lm,
        "target_landmarks": truth[lm],
        "source_sphere": src_sphere.vertices,
    }
