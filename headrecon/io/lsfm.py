"""LSFM (Large Scale Facial Model, Booth et al. 2016/2018) ``.mat`` importer.

Layout assumed (the menpo/LSFM release; MATLAB v5 or v7.3)::

    mean         (3N,) or (1, 3N) or (3N, 1)  float, xyzxyz, mm
    components   (K, 3N) or (3N, K)           float, principal components U (orthonormal
                                               in the release)
    eigenvalues  (K,)                          float, variances lambda (mm^2), descending
    trilist      (F, 3)                        int, 0-based vertex ids

The file defines the Gaussian ``N(mean, U diag(lambda) U^T)`` (menpo's ``PCAModel``:
``instance = mean + U^T (sqrt(lambda) c)``). Components that are not orthonormal are
re-decomposed exactly by a thin SVD (logged; ``extra["basis_reorthonormalized"]``).

LSFM is a face model: region ``face`` = all vertices. No landmarks are stored in the file.
``scale`` multiplies positions (and the standard deviations) if a release is not in mm.
Licence: the LSFM models are licence-gated (non-commercial research); the importer
records ``"LSFM (non-commercial research licence)"``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import FileFormatError, HeadreconError
from ..model import Model, ModelInfo
from ..provenance import files_source_id
from ._common import checked, faces_from, flat_to_vertices, pca_from_basis
from ._mat import get, read_mat

__all__ = ["load_lsfm"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"


def _orient(path: Path, comp: np.ndarray, n3: int, name: str) -> np.ndarray:
    """A component matrix as (3N, K), from (K, 3N) or (3N, K)."""
    if comp.ndim != 2:
        raise FileFormatError(path, f"{name}: expected a 2-D matrix, got shape {comp.shape}")
    if comp.shape[0] == n3:
        return comp
    if comp.shape[1] == n3:
        return comp.T
    raise FileFormatError(
        path, f"{name}: expected shape (K, {n3}) or ({n3}, K) to match the mean, got {comp.shape}"
    )


def load_lsfm(path: str | os.PathLike[str], *, scale: float = 1.0, name: str = "lsfm") -> Model:
    """Import an LSFM ``.mat`` model (layout in the module docstring)."""
    return mat_pca_model(
        path, fmt="lsfm", importer_version=IMPORTER_VERSION, scale=scale, name=name,
        mean=("mean", "the mean shape"), basis=("components", "the components"),
        variances=("eigenvalues", "the eigenvalues"), faces=("trilist",), one_based=False,
        licence="LSFM (non-commercial research licence)", face_region=True)


def mat_pca_model(path: str | os.PathLike[str], *, fmt: str, importer_version: str,
                  scale: float, name: str, mean: tuple[str, str], basis: tuple[str, str],
                  variances: tuple[str, str], faces: tuple[str, ...], one_based: bool,
                  licence: str, face_region: bool) -> Model:
    """A model from a ``.mat`` file of one PCA shape model (LSFM's and LYHM's layouts).

    ``mean``, ``basis``, ``variances``: (key, description) of the flat mean (3N,), the
    orthonormal components (K, 3N) or (3N, K) and the eigenvalues (K,); ``faces``: the
    keys tried for the triangle list, ``one_based`` its indexing. Positions are
    multiplied by ``scale`` and variances by ``scale**2``; ``face_region``: every vertex
    is the ``face`` region.
    """
    path = Path(path).expanduser()
    doc = read_mat(path)
    flat = checked(path, get(path, doc, mean[0], what=mean[1]), mean[0]).reshape(-1)
    n3 = flat.size
    comp = _orient(path, checked(path, get(path, doc, basis[0], what=basis[1]), basis[0]), n3,
                   basis[0])
    eig = checked(path, get(path, doc, variances[0], what=variances[1]),
                  variances[0]).reshape(-1)
    mean_v = flat_to_vertices(path, flat, mean[0]) * scale
    tri = faces_from(path, get(path, doc, *faces, what="the triangle list"), len(mean_v),
                     one_based=one_based, name=faces[0])
    shape, facts = pca_from_basis(path, mean_v, comp, eig * scale**2, tri, what=basis[0])
    try:
        return Model(
            shape=shape,
            regions={"face": np.arange(len(mean_v))} if face_region else {},
            info=ModelInfo(source_id=files_source_id(fmt, importer_version, [path],
                                                     settings={"scale": scale}),
                           name=name, source_format=fmt, licence=licence,
                           provenance=f"{fmt.upper()} .mat imported by headrecon from {path}",
                           extra={"scale": scale, **facts}),
        )
    except HeadreconError as exc:
        raise FileFormatError(path, f"inconsistent model: {exc}") from exc
