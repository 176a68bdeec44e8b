"""PCA model building from registered meshes (Booth et al. 2016's LSFM pipeline, Sec. 3).

Registered meshes (same template, e.g. by :func:`headrecon.registration.nricp`) are
aligned by generalized Procrustes analysis and a PCA model is fitted by thin SVD
(:func:`headrecon.pca.fit_pca`); the number of components is given as a count or as the
share of variance to keep.

Given a :class:`~headrecon.shape_source.ShapeSource` instead of meshes, the same model is
built without ever holding the meshes together: streaming GPA
(:func:`~headrecon.registration.generalized_procrustes_stream`, one pass per iteration)
then the exact block-Gram PCA (:func:`headrecon.pca.fit_pca_stream`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from .._validate import as_array, check_faces
from ..errors import InvalidInputError, ShapeMismatchError
from ..landmarks import LandmarkSet
from ..mesh import Mesh
from ..model import Model, ModelInfo
from ..pca import fit_pca, fit_pca_stream
from ..shape_source import ShapeSource
from .gpa import generalized_procrustes, generalized_procrustes_stream

__all__ = ["build_model"]


def _stack(meshes: object, faces: object | None) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(meshes, Sequence) and meshes and all(isinstance(m, Mesh) for m in meshes):
        first = meshes[0]
        for i, m in enumerate(meshes[1:], start=1):
            first.check_same_topology(m, name=f"meshes[{i}]")
        x = np.stack([m.vertices for m in meshes])
        f = first.faces if faces is None else check_faces(faces, first.n_vertices)
        return x, f
    x = as_array(meshes, "meshes")
    if x.ndim != 3 or x.shape[2] != 3:
        raise ShapeMismatchError(
            f"meshes: expected a list of Mesh or an array (N, V, 3), got shape {tuple(x.shape)}"
        )
    if faces is None:
        raise InvalidInputError("faces: expected a triangle list when meshes is an array")
    return x, check_faces(faces, x.shape[1])


def build_model(
    meshes: Sequence[Mesh] | np.ndarray | ShapeSource,
    faces: object | None = None,
    *,
    n_components: int | None = None,
    variance_ratio: float | None = None,
    align: bool = True,
    scale: bool = False,
    alignment_weights: object | None = None,
    landmarks: LandmarkSet | None = None,
    regions: Mapping[str, np.ndarray] | None = None,
    info: ModelInfo | None = None,
    block_size: int = 512,
) -> Model:
    """Build a PCA shape model from meshes in correspondence.

    Args:
        meshes: N meshes on one template (list of :class:`~headrecon.Mesh`), (N, V, 3)
            vertices, mm, or a :class:`~headrecon.shape_source.ShapeSource` (read batch by
            batch: streaming GPA and PCA, the same model up to float rounding).
        faces: (F, 3) triangle list (required for an array or a source; default: the
            meshes').
        n_components: keep this many modes, or
        variance_ratio: keep the fewest modes explaining this share of the variance
            (neither: keep all N - 1 non-degenerate modes).
        align: generalized Procrustes alignment first (Gower 1975) — removes pose.
        scale: with ``align``, also remove size (similarity GPA). Default ``False``: head
            size is part of the shape variation a head model should describe.
        alignment_weights: optional (V,) per-vertex weights of the alignment.
        landmarks, regions: carried into the model (same template).
        info: metadata; the build parameters are added to ``info.extra``.
        block_size: with a source, shapes held at once for the PCA's Gram matrix
            (:func:`headrecon.pca.fit_pca_stream`).

    Returns:
        A :class:`~headrecon.Model` (identity only; no expressions).
    """
    if isinstance(meshes, ShapeSource):
        if faces is None:
            raise InvalidInputError("faces: expected a triangle list when meshes is a "
                                    "ShapeSource")
        x, f = meshes, check_faces(faces, meshes.n_vertices)
    else:
        x, f = _stack(meshes, faces)
    n = len(x)
    if n < 2:
        raise InvalidInputError(f"meshes: expected at least 2 meshes, got {n}")
    streaming = isinstance(x, ShapeSource)
    extra: dict[str, object] = {"n_meshes": n, "align": align, "scale": scale,
                                "streaming": streaming}
    if align:
        if streaming:
            gpa = generalized_procrustes_stream(x, weights=alignment_weights, scale=scale)
            x = gpa.aligned(x)
        else:
            gpa = generalized_procrustes(x, weights=alignment_weights, scale=scale)
            x = np.asarray(gpa.aligned)
        extra.update(gpa_iterations=gpa.n_iterations, gpa_converged=gpa.converged,
                     gpa_rms_mm=gpa.rms)
    if streaming:
        shape = fit_pca_stream(x, f, n_components=n_components, variance_ratio=variance_ratio,
                               block_size=block_size)
        extra.update(batch_size=x.batch_size, block_size=block_size)
    else:
        shape = fit_pca(x, f, n_components=n_components, variance_ratio=variance_ratio)
    extra.update(n_components=shape.n_components,
                 explained_variance_total_mm2=float(shape.variances.sum()))
    if variance_ratio is not None:
        extra["variance_ratio"] = variance_ratio
    base = info or ModelInfo(name="built", source_format="native",
                             provenance="headrecon.registration.build_model")
    info = replace(base, extra={**dict(base.extra), "build": extra})
    return Model(
        shape=shape,
        landmarks=landmarks if landmarks is not None else LandmarkSet.empty(),
        regions=dict(regions or {}),
        info=info,
    )
