"""The native model format: one ``.npz`` of arrays plus JSON metadata.

Layout (format version 1)::

    metadata.json         uint8 bytes of a UTF-8 JSON object (see below)
    shape/mean            (V, 3)  float64, mm
    shape/basis           (3V, K) float64, orthonormal columns, xyzxyz rows
    shape/variances       (K,)    float64, mm^2
    faces                 (F, 3)  int64
    expressions/offsets   (E, V, 3) float64, mm           (if the model has expressions)
    landmarks/triangles   (L, 3)  int64
    landmarks/weights     (L, 3)  float64
    regions/<name>        (R,)    int64 vertex ids
    uv, uv_faces          (T, 2) float64, (F, 3) int64      (optional)

``metadata.json`` holds ``format`` ("headrecon-model"), ``format_version``, ``units``,
``info`` (name, source_format, licence, provenance, extra, source_id), ``expression_names``,
``landmark_names`` and ``region_names``. Files are read with ``allow_pickle=False`` and
written atomically.

``info.source_id`` (:mod:`headrecon.provenance`) keys the model's artifacts (empty: the
model declared none). Files written before it existed (no ``source_id`` key) load with a
source id derived from the file's SHA-256 (a WARNING says so once per file).
"""

from __future__ import annotations

import json
import logging
import os
import zipfile
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..blendshapes import Blendshapes
from ..errors import FileFormatError, HeadreconError
from ..landmarks import LandmarkSet
from ..model import Model, ModelInfo
from ..pca import ORTHONORMAL_TOL, PCAModel

__all__ = ["save_model", "load_model", "FORMAT_NAME", "FORMAT_VERSION"]

log = logging.getLogger(__name__)

# What zipfile/np.load raise on a corrupt archive: a flipped bit in a zip header can
# announce an unknown compression method (NotImplementedError) or encryption
# (RuntimeError), besides BadZipFile and truncation errors.
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError,
               NotImplementedError, RuntimeError)

FORMAT_NAME = "headrecon-model"
FORMAT_VERSION = 1


def save_model(model: Model, path: str | os.PathLike[str]) -> Path:
    """Write ``model`` to ``path`` (``.npz``) atomically; returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        raise HeadreconError(f"{path}: expected a .npz file name for a native model")
    meta = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "units": "mm",
        "info": model.info.to_dict(),
        "expression_names": list(model.expression_names),
        "landmark_names": list(model.landmarks.names),
        "region_names": list(model.regions),
    }
    arrays: dict[str, np.ndarray] = {
        "metadata.json": np.frombuffer(json.dumps(meta, indent=1).encode(), dtype=np.uint8),
        "shape/mean": model.shape.mean,
        "shape/basis": model.shape.basis,
        "shape/variances": model.shape.variances,
        "faces": model.shape.faces,
        "landmarks/triangles": model.landmarks.triangles,
        "landmarks/weights": model.landmarks.weights,
    }
    if model.expressions is not None:
        arrays["expressions/offsets"] = model.expressions.offsets
    for name, ids in model.regions.items():
        arrays[f"regions/{name}"] = ids
    if model.uv is not None:
        arrays["uv"] = model.uv
        arrays["uv_faces"] = model.uv_faces
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _get(npz, key: str, path: Path) -> np.ndarray:
    if key not in npz.files:
        raise FileFormatError(path, f"missing array {key!r} (not a headrecon model?)")
    try:
        return npz[key]
    except ValueError as exc:  # object arrays refused by allow_pickle=False
        raise FileFormatError(path, f"array {key!r} is not a plain numeric array") from exc
    except _ZIP_ERRORS as exc:
        raise FileFormatError(path, f"array {key!r} is corrupt: {exc}") from exc


_WARNED: set[str] = set()


def _undeclared_source_id(path: Path) -> str:
    """The source id of a native file written before models declared one: the file's own
    SHA-256 (WARNING once per file)."""
    from ..provenance import files_source_id

    sid = files_source_id("native-file", "1", [path])
    if str(path) not in _WARNED:
        _WARNED.add(str(path))
        log.warning("%s declares no source id (written by an older headrecon); using its "
                    "file's SHA-256 (%s): artifacts built for the model it was saved from "
                    "are not found until it is re-imported or re-saved with one", path, sid)
    return sid


def load_model(path: str | os.PathLike[str], *, check: bool = True) -> Model:
    """Read a native model.

    Args:
        path: a ``.npz`` written by :func:`save_model`.
        check: also verify that the basis is orthonormal (to ``ORTHONORMAL_TOL``).

    Raises:
        FileFormatError: the file is missing pieces, corrupt, or inconsistent.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, "no such file")
    try:
        npz = np.load(path, allow_pickle=False)
    except (ValueError, *_ZIP_ERRORS) as exc:
        raise FileFormatError(path, f"not a readable .npz archive ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise FileFormatError(path, "expected an .npz archive, got a single .npy array")
    with npz:
        raw = _get(npz, "metadata.json", path)
        try:
            meta = json.loads(bytes(raw.astype(np.uint8)).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FileFormatError(path, f"metadata.json is not valid JSON ({exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise FileFormatError(path, f"expected format {FORMAT_NAME!r} in metadata")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise FileFormatError(
                path, f"expected format_version {FORMAT_VERSION}, got {version!r}"
            )
        try:
            shape = PCAModel(
                _get(npz, "shape/mean", path),
                _get(npz, "shape/basis", path),
                _get(npz, "shape/variances", path),
                _get(npz, "faces", path),
            )
            expressions = None
            if meta.get("expression_names"):
                expressions = Blendshapes(
                    tuple(meta["expression_names"]), _get(npz, "expressions/offsets", path)
                )
            landmarks = LandmarkSet(
                tuple(meta.get("landmark_names", [])),
                _get(npz, "landmarks/triangles", path),
                _get(npz, "landmarks/weights", path),
            )
            regions = {n: _get(npz, f"regions/{n}", path) for n in meta.get("region_names", [])}
            uv = _get(npz, "uv", path) if "uv" in npz.files else None
            uv_faces = _get(npz, "uv_faces", path) if "uv_faces" in npz.files else None
            info = dict(meta.get("info", {}))
            if "source_id" not in info:  # written before models declared one
                info["source_id"] = _undeclared_source_id(path)
            model = Model(
                shape=shape,
                expressions=expressions,
                landmarks=landmarks,
                regions=regions,
                uv=uv,
                uv_faces=uv_faces,
                info=ModelInfo(**{k: info[k] for k in info if k in ModelInfo.__dataclass_fields__}),
            )
        except FileFormatError:
            raise
        except (HeadreconError, TypeError, KeyError) as exc:
            raise FileFormatError(path, f"inconsistent model: {exc}") from exc
    if check and shape.n_components:
        err = shape.orthonormality_error()
        if err > ORTHONORMAL_TOL:
            raise FileFormatError(path, f"basis is not orthonormal (max |U^T U - I| = {err:.2e})")
    return model
