"""LYHM (Liverpool-York Head Model, Dai et al. 2017/2020) ``.mat`` importer.

Layout assumed (MATLAB v5 via scipy, or v7.3/HDF5 via h5py)::

    shp.mu       (3N,) / (1, 3N) / (3N, 1)  float, xyzxyz, mm
    shp.eigVec   (3N, K)  (or (K, 3N))       float, eigenvectors U (orthonormal in the
                                             release)
    shp.eigVal   (K,)                        float, eigenvalues = variances (mm^2)
    faces        (F, 3) or (3, F)            int, **1-based** vertex ids; looked up as
                 ``faces``, ``tri``, ``fcs``, ``trilist``, ``F`` at the top level or inside
                 ``shp``

The Gaussian is ``N(mu, U diag(eigVal) U^T)``; eigenvectors that are not orthonormal are
re-decomposed exactly by a thin SVD (logged; ``extra["basis_reorthonormalized"]``).
LYHM is a full-head model; the file does not say which vertices are face, ears, ...,
so no regions are set. ``scale`` multiplies positions if a release is not in mm.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import FileFormatError, HeadreconError
from ..model import Model, ModelInfo
from ..provenance import files_source_id
from ._common import checked, faces_from, flat_to_vertices, pca_from_basis
from ._mat import get, read_mat
from .lsfm import _orient

__all__ = ["load_lyhm"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"

_FACE_KEYS = ("faces", "tri", "fcs", "trilist", "F", "shp.faces", "shp.tri", "shp.fcs",
              "shp.trilist")


def load_lyhm(path: str | os.PathLike[str], *, scale: float = 1.0, name: str = "lyhm") -> Model:
    """Import an LYHM ``.mat`` model (layout in the module docstring)."""
    path = Path(path).expanduser()
    doc = read_mat(path)
    mean = checked(path, get(path, doc, "shp.mu", what="the mean shape"), "shp.mu").reshape(-1)
    n3 = mean.size
    vec = _orient(path, checked(path, get(path, doc, "shp.eigVec", what="the eigenvectors"),
                                "shp.eigVec"), n3, "shp.eigVec")
    val = checked(path, get(path, doc, "shp.eigVal", what="the eigenvalues"),
                  "shp.eigVal").reshape(-1)
    mean_v = flat_to_vertices(path, mean, "shp.mu") * scale
    faces = faces_from(path, get(path, doc, *_FACE_KEYS, what="the triangle list"),
                       len(mean_v), one_based=True)
    shape, facts = pca_from_basis(path, mean_v, vec, val * scale**2, faces, what="shp.eigVec")
    try:
        return Model(
            shape=shape,
            info=ModelInfo(source_id=files_source_id("lyhm", IMPORTER_VERSION, [path],
                                                     settings={"scale": scale}),
                           name=name, source_format="lyhm",
                           licence="LYHM (academic licence, University of York)",
                           provenance=f"LYHM .mat imported by headrecon from {path}",
                           extra={"scale": scale, **facts}),
        )
    except HeadreconError as exc:
        raise FileFormatError(path, f"inconsistent model: {exc}") from exc
