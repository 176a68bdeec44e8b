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

from ..model import Model
from .lsfm import mat_pca_model

__all__ = ["load_lyhm"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"

_FACE_KEYS = ("faces", "tri", "fcs", "trilist", "F", "shp.faces", "shp.tri", "shp.fcs",
              "shp.trilist")


def load_lyhm(path: str | os.PathLike[str], *, scale: float = 1.0, name: str = "lyhm") -> Model:
    """Import an LYHM ``.mat`` model (layout in the module docstring)."""
    return mat_pca_model(
        path, fmt="lyhm", importer_version=IMPORTER_VERSION, scale=scale, name=name,
        mean=("shp.mu", "the mean shape"), basis=("shp.eigVec", "the eigenvectors"),
        variances=("shp.eigVal", "the eigenvalues"), faces=_FACE_KEYS, one_based=True,
        licence="LYHM (academic licence, University of York)", face_region=False)
