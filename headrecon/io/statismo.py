"""statismo HDF5 shape models (read and write): scalismo, statismo, BFM 2017/2019.

Layout, as statismo's ``IO::LoadStatisticalModel`` / ``SaveStatisticalModel`` and
scalismo's ``StatismoIO.readStatismoPDM`` / ``writeStatismoPDM`` read and write it
(sources cited in ``docs/formats.md``)::

    /version/majorVersion, /version/minorVersion   int scalars; statismo looks in the model
                                                   root, scalismo at the file root; absent:
                                                   0.8 (statismo's rule)
    /representer                                   attrs name, version, datasetType
        points   (3, N) float                      the reference, one column a point
        cells    (3, F) int                        0-based triangles (POLYGON_MESH only)
    /model
        mean          (3N,) float                  xyzxyz, the mean shape (points, not a
                                                   deformation)
        pcaBasis      (3N, K) float
        pcaVariance   (K,) float                   variances lambda
        noiseVariance scalar float                 sigma^2 of isotropic noise
    /modelinfo/build-time, scores, modelBuilder-i/{builderName, buildTime, dataInfo/,
        parameters/}                               build info (statismo's ModelInfo)

**The Gaussian a file defines** (statismo ``StatisticalModel``: ``W = U diag(sqrt(lambda))``,
covariance ``W W^T + sigma^2 I``; scalismo: ``PointDistributionModel(reference,
mean - reference, lambda, U)``)::

    version 0.9, 1.x   U = pcaBasis, taken as it is (orthonormal or not)
    version 0.8        U = pcaBasis / sqrt(lambda)   (an old scaled basis; columns with
                       lambda <= 1e-8 become 0, as scalismo does)

A ``U`` that is not orthonormal is re-decomposed exactly by a thin SVD of
``U diag(sqrt(lambda))`` (:func:`headrecon.io._common.pca_from_basis`; logged, recorded in
``ModelInfo.extra``), so the imported model has the file's covariance. ``noiseVariance``
is kept as ``extra["noise_variance_mm2"]`` (headrecon's PCA model has no noise term) and
written back by :func:`save_statismo`.

Representers: ``datasetType`` ``POLYGON_MESH`` (triangle ``cells`` required) and
``POINT_SET`` (no cells: a model without faces). ``VOLUME_MESH``, ``LINE_MESH``, images
and the legacy ``vtkPolyDataRepresenter`` / ``itkMeshRepresenter`` (which embed the
reference as a VTK file instead of ``points``/``cells``) are refused with a message.
A representer without ``datasetType`` but with ``points`` and triangle ``cells`` (BFM) is
read as a mesh.

BFM 2017/2019 put one such model under each of ``/shape``, ``/color`` and
``/expression``. The importer reads ``/shape`` (or the root when ``/model`` is there) as
identity; an ``/expression`` PCA model becomes blendshapes ``expression_pca_NNN`` whose
offsets are ``U_e sqrt(lambda_e)`` (weights are standard-normal coefficients) and whose
mean is added to the identity mean. ``scale`` multiplies positions (e.g. 1000 for a model
in metres) and variances by ``scale**2``.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from ..blendshapes import Blendshapes
from ..errors import DependencyError, FileFormatError, HeadreconError
from ..model import Model, ModelInfo
from ..provenance import files_source_id
from ._common import checked, faces_from, flat_to_vertices, pca_from_basis
from .atomic import atomic_path

__all__ = ["load_statismo", "save_statismo", "SUPPORTED_VERSIONS"]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"

log = logging.getLogger(__name__)

SUPPORTED_VERSIONS = "0.8, 0.9, 1.x"
_LEGACY_REPRESENTERS = ("vtkPolyDataRepresenter", "itkMeshRepresenter")
# scalismo's extractOrthonormalPCABasisMatrix: 1/sqrt(lambda) only above this, else 0.
_OLD_BASIS_MIN_STD = 1e-8


def _h5py():
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - h5py is a dependency
        raise DependencyError("statismo files need h5py (pip install h5py)") from exc
    return h5py


def _text(v) -> str:
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray) and v.size == 1:
        return _text(v.reshape(-1)[0])
    return str(v)


def _int_value(path: Path, obj, name: str) -> int:
    try:
        a = np.asarray(obj[()] if hasattr(obj, "shape") else obj)
        if a.dtype.kind in "SUO":
            return int(_text(a))
        if a.size != 1 or a.dtype.kind not in "iuf" or float(a.reshape(-1)[0]) % 1:
            raise ValueError(f"expected one integer, got {a!r}")
        return int(a.reshape(-1)[0])
    except (TypeError, ValueError) as exc:
        raise FileFormatError(path, f"{name}: unreadable ({exc})") from None


def _read_version(path: Path, *groups) -> tuple[tuple[int, int], str]:
    """(version, where it was found) from the first group holding ``version``.

    Datasets ``version/majorVersion`` + ``minorVersion`` (what statismo and scalismo
    write); attributes of the same names on the ``version`` group are accepted too.
    """
    for g in groups:
        if g is None or "version" not in g:
            continue
        v = g["version"]
        where = f"{v.name}"
        vals = []
        for key in ("majorVersion", "minorVersion"):
            if hasattr(v, "keys") and key in v:
                vals.append(_int_value(path, v[key], f"{where}/{key}"))
            elif key in v.attrs:
                vals.append(_int_value(path, v.attrs[key], f"{where} attribute {key}"))
            else:
                raise FileFormatError(path, f"{where}: expected {key} (a dataset or attribute)")
        return (vals[0], vals[1]), where
    return (0, 8), "none (no /version: statismo assumes 0.8)"


def _dataset(path: Path, group, name: str, what: str) -> np.ndarray:
    if name not in group:
        raise FileFormatError(path, f"missing {group.name.rstrip('/')}/{name} ({what})")
    try:
        return checked(path, group[name][()], f"{group.name}/{name}")
    except (OSError, TypeError, ValueError) as exc:
        if isinstance(exc, FileFormatError):
            raise
        raise FileFormatError(path, f"{group.name}/{name}: unreadable ({exc})") from None


def _read_representer(path: Path, root, n: int) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """(faces (F, 3) int64, reference points (N, 3) | None, attributes) of ``root``."""
    if "representer" not in root:
        raise FileFormatError(path, f"missing {root.name.rstrip('/')}/representer group")
    rep = root["representer"]
    attrs = {k: _text(v) for k, v in rep.attrs.items()}
    name = attrs.get("name", "")
    dtype = attrs.get("datasetType")
    where = rep.name
    if "points" not in rep and name in _LEGACY_REPRESENTERS:
        raise FileFormatError(path, f"{where}: the legacy representer {name!r} stores its "
                              "reference as an embedded VTK file; expected representer/points "
                              "and cells (statismo >= 0.9 layout)")
    if dtype is not None and dtype not in ("POLYGON_MESH", "POINT_SET"):
        raise FileFormatError(path, f"{where}: datasetType {dtype!r}: expected POLYGON_MESH "
                              "(a triangle mesh) or POINT_SET")
    points = None
    if "points" in rep:
        pts = _dataset(path, rep, "points", "the reference points")
        if pts.ndim != 2 or pts.shape[0] != 3:
            raise FileFormatError(path, f"{where}/points: expected shape (3, N), got {pts.shape}")
        if pts.shape[1] != n:
            raise FileFormatError(path, f"{where}/points: {pts.shape[1]} points, the mean has {n}")
        points = pts.T
    if dtype == "POINT_SET":
        return np.zeros((0, 3), np.int64), points, attrs
    if "cells" not in rep:
        raise FileFormatError(path, f"missing {where}/cells (the triangle list of a "
                              f"{dtype or 'mesh'} representer)")
    cells = checked(path, rep["cells"][()], f"{where}/cells", ndim=2)
    if cells.shape[0] != 3:
        raise FileFormatError(path, f"{where}/cells: expected shape (3, F) (triangles), got "
                              f"{cells.shape}")
    faces = faces_from(path, cells, n, one_based=False, name=f"{where}/cells")
    return faces, points, attrs


def _read_pca(path: Path, root, version: tuple[int, int], scale: float, what: str):
    """(mean (N,3), U (3N,K), lambda (K,), noise | None) of a group, by the version's rule."""
    if "model" not in root:
        raise FileFormatError(path, f"missing {root.name.rstrip('/')}/model group")
    g = root["model"]
    mean = _dataset(path, g, "mean", "the mean").reshape(-1)
    basis = _dataset(path, g, "pcaBasis", "the PCA basis")
    var = _dataset(path, g, "pcaVariance", "the PCA variances").reshape(-1)
    if basis.ndim != 2 or basis.shape[0] != mean.size:
        raise FileFormatError(
            path, f"{g.name}/pcaBasis: expected shape ({mean.size}, K), got {basis.shape}"
        )
    if var.size != basis.shape[1]:
        raise FileFormatError(
            path, f"{g.name}/pcaVariance: expected {basis.shape[1]} values, got {var.size}"
        )
    if (var < 0).any():
        raise FileFormatError(path, f"{g.name}/pcaVariance: expected >= 0, got min "
                              f"{var.min():.3g}")
    major, minor = version
    if (major, minor) == (0, 8):
        std = np.sqrt(var)
        inv = np.where(std > _OLD_BASIS_MIN_STD, 1.0 / np.maximum(std, _OLD_BASIS_MIN_STD), 0.0)
        basis = basis * inv[None, :]
        log.info("%s: %s: statismo 0.8 stores U diag(sqrt(lambda)); divided by sqrt(lambda)",
                 path, what)
    elif not ((major, minor) == (0, 9) or major == 1):
        raise FileFormatError(path, f"statismo version {major}.{minor}: expected one of "
                              f"{SUPPORTED_VERSIONS}")
    noise = None
    if "noiseVariance" in g:
        nv = checked(path, g["noiseVariance"][()], f"{g.name}/noiseVariance").reshape(-1)
        if nv.size != 1 or nv[0] < 0:
            raise FileFormatError(path, f"{g.name}/noiseVariance: expected one value >= 0, got "
                                  f"{nv.tolist()}")
        noise = float(nv[0]) * scale**2
    return flat_to_vertices(path, mean, f"{g.name}/mean") * scale, basis, var * scale**2, noise


def load_statismo(
    path: str | os.PathLike[str], *, scale: float = 1.0, name: str | None = None
) -> Model:
    """Import a statismo / scalismo / BFM HDF5 model (rules in the module docstring).

    Args:
        path: the ``.h5`` file.
        scale: multiplies positions to give mm (variances by ``scale**2``).
        name: model name (default: the file stem).

    Returns:
        A :class:`Model` whose identity Gaussian is the file's (mean, covariance
        ``U diag(lambda) U^T``); ``info.extra`` records ``statismo_version``,
        ``version_from``, ``layout``, ``noise_variance_mm2``, ``representer``
        (its attributes), ``basis_orthonormality_error`` and ``basis_reorthonormalized``.
    """
    path = Path(path).expanduser()
    h5py = _h5py()
    if not path.is_file():
        raise FileFormatError(path, "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise FileFormatError(path, f"not a readable HDF5 file ({exc})") from None
    try:
        with f:
            if "model" in f:
                root, layout = f, "statismo"
            elif "shape" in f and "model" in f["shape"]:
                root, layout = f["shape"], "bfm"
            else:
                raise FileFormatError(path, "expected a /model or /shape/model group "
                                      f"(statismo layout); found {sorted(f.keys())}")
            version, version_from = _read_version(path, root, f)
            if version_from.startswith("none"):
                log.warning("%s: no /version group; assuming statismo 0.8 (a scaled basis), "
                            "as statismo's loader does", path)
            mean, basis, var, noise = _read_pca(path, root, version, scale, "identity")
            faces, points, rep_attrs = _read_representer(path, root, len(mean))
            extra: dict = {"statismo_version": f"{version[0]}.{version[1]}",
                           "version_from": version_from, "layout": layout, "scale": scale,
                           "representer": rep_attrs}
            if noise is not None:
                extra["noise_variance_mm2"] = noise
            if points is not None:
                extra["reference_minus_mean_max_mm"] = float(
                    np.abs(points * scale - mean).max(initial=0.0))
            expr = None
            if layout == "bfm" and "expression" in f:
                eg = f["expression"]
                ev = _read_version(path, eg, f)[0] if "version" in eg else version
                emean, ebasis, evar, _ = _read_pca(path, eg, ev, scale, "/expression")
                if len(emean) != len(mean):
                    raise FileFormatError(path, f"/expression has {len(emean)} points, /shape "
                                          f"{len(mean)}")
                expr = (emean, ebasis, evar)
    except FileFormatError:
        raise
    except (OSError, KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
        raise FileFormatError(path, f"corrupt statismo file ({type(exc).__name__}: {exc})") \
            from None
    expressions = None
    if expr is not None:
        emean, ebasis, evar = expr
        epca, efacts = pca_from_basis(path, emean, ebasis, evar, faces,
                                      what="/expression/model/pcaBasis")
        scaled = epca.scaled_basis
        names = tuple(f"expression_pca_{i:03d}" for i in range(scaled.shape[1]))
        expressions = Blendshapes(names, scaled.T.reshape(len(names), -1, 3))
        mean = mean + emean
        extra["expression_weights"] = ("standard-normal PCA coefficients (expression PCA; its "
                                       "mean is added to the identity mean)")
        extra["expression_basis_reorthonormalized"] = efacts["basis_reorthonormalized"]
    shape, facts = pca_from_basis(path, mean, basis, var, faces, what="model/pcaBasis")
    extra.update(facts)
    try:
        return Model(
            shape=shape,
            expressions=expressions,
            info=ModelInfo(source_id=files_source_id("statismo", IMPORTER_VERSION, [path],
                                                     settings={"scale": scale}),
                           name=name or path.stem, source_format="statismo",
                           licence="see the model's own licence (statismo/BFM files carry "
                           "none)", provenance=f"statismo HDF5 imported by headrecon from "
                           f"{path}", extra=extra),
        )
    except HeadreconError as exc:
        raise FileFormatError(path, f"inconsistent model: {exc}") from exc


def _string(group, name: str, value: str) -> None:
    # Fixed-length ASCII/UTF-8 bytes: what statismo's HDF5Utils writes and reads back.
    group.create_dataset(name, data=np.bytes_(value.encode("utf-8")))


def save_statismo(
    model: Model, path: str | os.PathLike[str], *, dtype: type = np.float32,
    noise_variance: float | None = None,
) -> Path:
    """Write the identity part of ``model`` as a statismo 0.9 HDF5 file, atomically.

    The layout is the one both peers read (see the module docstring): ``/version``
    0.9 datasets at the root, ``representer`` with attributes ``name``
    (``itkStandardMeshRepresenter``, as scalismo writes), ``version`` and
    ``datasetType`` (``POLYGON_MESH``, or ``POINT_SET`` for a model without faces),
    ``points`` (3, N) and ``cells`` (3, F) int32; ``model/`` with the orthonormal basis
    (0.9 convention), variances, mean and ``noiseVariance``; ``modelinfo/`` with
    ``build-time``, the dummy 1x1 ``scores`` statismo writes for "no scores" and one
    ``modelBuilder-0`` whose ``parameters`` hold the headrecon name, licence and
    provenance.

    Args:
        model: the model; its expressions, landmarks, regions and uv are not part of the
            format and are not written (logged).
        path: output ``.h5``.
        dtype: float32 is what statismo and scalismo write; float64 keeps values exact.
        noise_variance: sigma^2 in mm^2; default ``model.info.extra["noise_variance_mm2"]``
            (from an imported statismo file), else 0.
    """
    path = Path(path)
    h5py = _h5py()
    s = model.shape
    if noise_variance is None:
        noise_variance = float(model.info.extra.get("noise_variance_mm2", 0.0))
    if not np.isfinite(noise_variance) or noise_variance < 0:
        raise HeadreconError(f"noise_variance: expected a finite value >= 0, got "
                             f"{noise_variance}")
    dropped = [what for what, has in (("expressions", model.expressions is not None),
                                      ("landmarks", len(model.landmarks.names) > 0),
                                      ("regions", bool(model.regions)),
                                      ("uv", model.uv is not None)) if has]
    if dropped:
        log.info("%s: statismo files hold one PCA model; not written: %s", path,
                 ", ".join(dropped))
    stamp = time.strftime("%a %b %d %H:%M:%S %Y")
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        v = f.create_group("version")
        v.create_dataset("majorVersion", data=np.int32(0))
        v.create_dataset("minorVersion", data=np.int32(9))
        rep = f.create_group("representer")
        rep.attrs["name"] = np.bytes_(b"itkStandardMeshRepresenter")
        rep.attrs["version"] = np.bytes_(b"1.0")
        rep.attrs["datasetType"] = np.bytes_(b"POLYGON_MESH" if len(s.faces) else b"POINT_SET")
        rep.create_dataset("points", data=s.mean.T.astype(dtype))
        if len(s.faces):
            rep.create_dataset("cells", data=s.faces.T.astype(np.int32))
        m = f.create_group("model")
        m.create_dataset("mean", data=s.mean.reshape(-1).astype(dtype))
        m.create_dataset("pcaBasis", data=s.basis.astype(dtype))
        m.create_dataset("pcaVariance", data=s.variances.astype(dtype))
        m.create_dataset("noiseVariance", data=dtype(noise_variance))
        info = f.create_group("modelinfo")
        _string(info, "build-time", stamp)
        info.create_dataset("scores", data=np.zeros((1, 1), dtype=dtype))
        b = info.create_group("modelBuilder-0")
        _string(b, "builderName", "headrecon save_statismo")
        _string(b, "buildTime", stamp)
        b.create_group("dataInfo")
        par = b.create_group("parameters")
        for key, value in (("headrecon_name", model.info.name),
                           ("licence", model.info.licence),
                           ("provenance", model.info.provenance or "none")):
            _string(par, key, value)
    return path
