"""Synthetic registration problems with known ground truth (no third-party data).

An open head-shaped patch (an icosphere mapped to an ellipsoid with a nose bump) and a
different, finer meshing of the same surface under a known smooth non-rigid displacement
and a similarity: the ground-truth problem of the NICP tests and of
``benchmarks/nricp.py``. numpy only; units mm.

:func:`stand_in_model` makes a model in a topology the project has not seen from an
annotated one (midpoint subdivision, shuffled vertex order, another mean), keeping its
landmarks and regions as the truth: the stand-in of ``models prepare``'s tests and of
``benchmarks/prepare.py``.
"""

from __future__ import annotations

import numpy as np

from ..camera import axis_angle_to_matrix
from ..landmarks import LandmarkSet
from ..mesh import Mesh
from ..model import Model, ModelInfo
from ..pca import PCAModel
from .procrustes import SimilarityTransform

__all__ = [
    "icosphere",
    "head_surface",
    "face_patch",
    "deformation",
    "known_similarity",
    "farthest_points",
    "registration_problem",
    "smooth_warp",
    "stand_in_model",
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
    rotation = axis_angle_to_matrix(axis * ang)
    return SimilarityTransform(rotation, np.array([12.0, -30.0, 45.0]), 1.08)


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


def _midpoint_subdivision(faces: np.ndarray, n_vertices: int):
    """(W, faces') of one 1-to-4 midpoint subdivision: ``W`` (V + E, V) sparse, rows of the
    original vertices first (identity), then one row per edge (its midpoint)."""
    import scipy.sparse as sp

    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T + n_vertices  # (F, 3) midpoints of edges 01, 12, 20
    n_e = len(uniq)
    rows = np.concatenate([np.arange(n_vertices), np.repeat(np.arange(n_e) + n_vertices, 2)])
    cols = np.concatenate([np.arange(n_vertices), uniq.ravel()])
    vals = np.concatenate([np.ones(n_vertices), np.full(2 * n_e, 0.5)])
    w = sp.csr_matrix((vals, (rows, cols)), shape=(n_vertices + n_e, n_vertices))
    a, b, c = f.T
    ab, bc, ca = inv.T
    new = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                          np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    return w, new, uniq


def smooth_warp(points: np.ndarray, amplitude_mm: float, rng: np.random.Generator,
                wavelength_mm: float = 220.0, waves: int = 4) -> np.ndarray:
    """(P, 3) a smooth random displacement of ``points``: ``waves`` plane waves
    ``a_j sin(2 pi k_j . x / wavelength + phi_j)`` with random unit directions ``k_j``,
    amplitudes ``a_j`` of norm ``amplitude_mm`` and phases (a change no PCA of heads holds)."""
    k = rng.standard_normal((waves, 3))
    k /= np.linalg.norm(k, axis=1, keepdims=True)
    a = rng.standard_normal((waves, 3))
    a *= amplitude_mm / np.linalg.norm(a, axis=1, keepdims=True) / np.sqrt(waves)
    phi = rng.uniform(0, 2 * np.pi, waves)
    return np.sin(2 * np.pi * points @ k.T / wavelength_mm + phi) @ a


def stand_in_model(model: Model, *, seed: int = 0, sample_sigma: float = 1.0,
                   warp_mm: float = 0.0, n_components: int | None = None,
                   name: str = "stand-in", expressions: bool = False) -> Model:
    """``model`` remeshed into a topology nobody has seen, with its annotations as the truth.

    One 1-to-4 midpoint subdivision (the surface is unchanged, the vertex count about
    four times), the vertex order shuffled, and the mean moved to a random sample of the
    model (coefficients ``sample_sigma`` × N(0, 1)) plus, with ``warp_mm``, a smooth
    random warp of about that size (:func:`smooth_warp`), which the model's own modes
    cannot explain: a different mean head. The identity
    basis is carried by the same interpolation and re-decomposed (thin SVD of the scaled
    basis), so the Gaussian is the original's on the new vertices. Landmarks and regions
    are carried through the subdivision (a midpoint is in a region when both ends are)
    and the shuffle: they are the truth to compare a transfer with. UVs are dropped, and
    expressions unless ``expressions`` (the LYHM/LSFM releases have none; a FLAME-like
    stand-in does): then the offsets go through the same subdivision and shuffle.

    Args:
        model: an annotated model (mm).
        seed: seeds the permutation and the new mean.
        sample_sigma: size of the mean's change, standard deviations.
        n_components: keep this many modes (default all).
        expressions: keep ``model``'s expressions.

    Returns:
        A :class:`~headrecon.Model` with the truth landmarks and regions; strip them
        (``model.replace(landmarks=LandmarkSet.empty(), regions={})``) to get what a user
        would import.
    """
    rng = np.random.default_rng(seed)
    s = model.shape
    n = s.n_vertices
    w, faces, edges = _midpoint_subdivision(s.faces, n)
    k = s.n_components if n_components is None else min(int(n_components), s.n_components)
    c = sample_sigma * rng.standard_normal(s.n_components)
    mean = w @ s.instance(c)
    if warp_mm:
        mean = mean + smooth_warp(mean, warp_mm, rng)
    scaled = s.scaled_basis[:, :k].reshape(n, 3 * k)        # (V, 3K): v, (d, k)
    scaled = (w @ scaled).reshape(-1, k)                       # (3V', K)
    u, sv, _ = np.linalg.svd(scaled, full_matrices=False)
    n_new = w.shape[0]
    perm = rng.permutation(n_new)          # new vertex j is subdivided vertex perm[j]
    inv = np.argsort(perm)                 # subdivided vertex i is new vertex inv[i]
    rows = (3 * perm[:, None] + np.arange(3)).ravel()
    shape = PCAModel(mean[perm], u[rows], sv**2, inv[faces])
    in_region = {}
    for rname, ids in model.regions.items():
        mask = np.zeros(n, bool)
        mask[ids] = True
        sub = np.concatenate([mask, mask[edges[:, 0]] & mask[edges[:, 1]]])
        in_region[rname] = np.sort(inv[np.flatnonzero(sub)])
    lm = model.landmarks
    truth = LandmarkSet(lm.names, inv[lm.triangles], lm.weights)
    info = ModelInfo(name=name, source_format="native", licence=model.info.licence,
                     provenance=f"stand_in_model of {model.info.name} (seed {seed}, "
                     f"sample_sigma {sample_sigma}, warp_mm {warp_mm})")
    blend = None
    if expressions and model.expressions is not None:
        from ..blendshapes import Blendshapes

        off = np.stack([w @ o for o in model.expressions.offsets])[:, perm]
        blend = Blendshapes(model.expressions.names, off)
    return Model(shape=shape, landmarks=truth, regions=in_region, info=info,
                 expressions=blend)
