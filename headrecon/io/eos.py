"""eos / Surrey Face Model (SFM) files: cereal binary models and blendshapes.

Layout (little-endian cereal ``BinaryArchive``; eos ``include/eos/morphablemodel``)::

    MorphableModel  := uint32 class_version (0..4)
                       PcaModel shape
                       PcaModel colour                      (empty: mean has 0 rows)
                       [v >= 2] optional<ExpressionModel>   bool is_empty; if not empty:
                                                            int32 variant index
                                                            (0 = PcaModel, 1 = Blendshapes)
                                                            then the payload
                       [v >= 3] optional<map<string,int>>   bool is_empty; if not empty:
                                                            uint64 n, n x (string, int32)
                       vector<array<double,2>> texcoords    uint64 n, n x 2 float64
                       [v >= 4] vector<array<int,3>>        uint64 n, n x 3 int32
                                texture triangles
    PcaModel        := EigenVector mean (3N x 1)
                       EigenMatrix orthonormal basis (3N x K)
                       EigenVector eigenvalues (K x 1)
                       vector<array<int,3>> triangles       uint64 F, F x 3 int32
                       (files of older eos releases also store the rescaled basis
                       U diag(sqrt(lambda)) before the orthonormal one; detected by a
                       second 3N x K matrix header and skipped)
    EigenMatrix     := int32 rows, int32 cols, rows*cols float32, column-major
    Blendshapes     := uint64 n, n x (string name, EigenVector deformation (3N x 1))
    string          := uint64 length, bytes (UTF-8)

Class version 0 (eos before 0.7, OpenCV matrices; eos itself now refuses it) stores every
matrix as a ``cv::Mat``: int32 rows, int32 cols, int32 type (5 = CV_32F, 6 = CV_64F),
bool continuous, then the values row by row; its ``PcaModel`` holds the mean, the
rescaled basis ``U diag(sqrt(lambda))``, the orthonormal basis, the eigenvalues and the
triangles, and its texture coordinates are float32 pairs.

The Gaussian is ``N(mean, U diag(lambda) U^T)`` as eos uses it (``rescaled_pca_basis =
U diag(sqrt(lambda))``); a stored ``U`` that is not orthonormal is re-decomposed exactly
by a thin SVD on import (:func:`headrecon.io._common.pca_from_basis`, logged).

Vectors are xyzxyz. ``sfm_shape_3448.bin`` is class version 1 (mm).
``expression_blendshapes_3448.bin`` holds a bare ``Blendshapes`` vector.
``ibug_to_sfm.txt`` is TOML: ``[landmark_mappings]`` iBUG index (1-based) = vertex id.
``sfm_model_contours.json`` is ``{"model_contour": {"right_contour": [...],
"left_contour": [...]}}``; the contour vertices become landmarks
``contour_right_NN`` / ``contour_left_NN`` (1-based, in file order) and are also kept
in ``ModelInfo.extra["contours"]``.

eos texture coordinates have their origin at the top-left (eos writes ``1 - v`` to OBJ);
they are converted to headrecon's bottom-left origin (``v -> 1 - v``).
"""

from __future__ import annotations

import json
import logging
import os
import struct
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..blendshapes import Blendshapes
from ..errors import FileFormatError, HeadreconError, ModelNotFoundError
from ..landmarks import LandmarkSet, ibug_name
from ..model import Model, ModelInfo
from ..pca import PCAModel
from ..provenance import files_source_id
from ._common import pca_from_basis
from .atomic import atomic_path
from .mesh_io import _read_bytes

__all__ = [
    "EosPcaModel",
    "EosMorphableModel",
    "read_eos_model",
    "read_eos_blendshapes",
    "read_ibug_to_sfm",
    "read_sfm_contours",
    "load_sfm",
    "write_eos_model",
    "write_eos_blendshapes",
    "save_eos",
    "eos_from_model",
]

#: Bump when the import changes the model it makes from the same files (its source id,
#: :mod:`headrecon.provenance`, keys the artifacts built for it).
IMPORTER_VERSION = "1"

log = logging.getLogger(__name__)

SFM_SHAPE = "sfm_shape_3448.bin"
SFM_BLENDSHAPES = "expression_blendshapes_3448.bin"
SFM_LANDMARKS = "ibug_to_sfm.txt"
SFM_CONTOURS = "sfm_model_contours.json"


@dataclass(frozen=True, eq=False)
class EosPcaModel:
    """One eos ``PcaModel`` as stored.

    Attributes:
        mean: (3N,) float32 xyzxyz.
        basis: (3N, K) float32, orthonormal columns.
        eigenvalues: (K,) float32.
        triangles: (F, 3) int32.
    """

    mean: np.ndarray
    basis: np.ndarray
    eigenvalues: np.ndarray
    triangles: np.ndarray

    @property
    def is_empty(self) -> bool:
        return self.mean.size == 0


@dataclass(frozen=True, eq=False)
class EosMorphableModel:
    """An eos ``MorphableModel`` as stored (see the module docstring)."""

    version: int
    shape: EosPcaModel
    color: EosPcaModel
    expression: EosPcaModel | Blendshapes | None
    landmark_definitions: dict[str, int] | None
    texture_coordinates: np.ndarray  # (T, 2) float64, eos convention (origin top-left)
    texture_triangles: np.ndarray | None  # (F, 3) int32 or None


class _Cereal:
    """Bounds-checked reader of a cereal binary archive."""

    def __init__(self, path: Path, data: bytes) -> None:
        self.path, self.data, self.pos = path, data, 0

    def _need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise FileFormatError(
                self.path, f"truncated at byte {self.pos}: {what} needs {n} bytes, "
                f"{len(self.data) - self.pos} left"
            )

    def _unpack(self, fmt: str, what: str):
        size = struct.calcsize(fmt)
        self._need(size, what)
        val = struct.unpack_from(fmt, self.data, self.pos)[0]
        self.pos += size
        return val

    def u32(self, what: str) -> int:
        return self._unpack("<I", what)

    def i32(self, what: str) -> int:
        return self._unpack("<i", what)

    def u64(self, what: str) -> int:
        return self._unpack("<Q", what)

    def boolean(self, what: str) -> bool:
        b = self._unpack("<B", what)
        if b not in (0, 1):
            raise FileFormatError(self.path, f"byte {self.pos - 1}: {what}: expected a bool "
                                  f"(0 or 1), got {b}")
        return bool(b)

    def array(self, dtype: str, count: int, what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        self._need(count * dt.itemsize, what)
        out = np.frombuffer(self.data, dtype=dt, count=count, offset=self.pos).copy()
        self.pos += count * dt.itemsize
        return out

    def count(self, item_size: int, what: str) -> int:
        n = self.u64(f"{what} count")
        if n * item_size > len(self.data) - self.pos:
            raise FileFormatError(
                self.path, f"byte {self.pos - 8}: {what}: count {n} needs {n * item_size} "
                f"bytes, {len(self.data) - self.pos} left (corrupt or truncated)"
            )
        return n

    def string(self, what: str) -> str:
        n = self.count(1, what)
        raw = self.array("u1", n, what).tobytes()
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise FileFormatError(self.path, f"{what}: not UTF-8 text") from None

    def peek_dims(self) -> tuple[int, int] | None:
        if self.pos + 8 > len(self.data):
            return None
        return struct.unpack_from("<ii", self.data, self.pos)

    def matrix(self, what: str) -> np.ndarray:
        rows = self.i32(f"{what} rows")
        cols = self.i32(f"{what} cols")
        if rows < 0 or cols < 0:
            raise FileFormatError(self.path, f"{what}: negative size {rows} x {cols}")
        flat = self.array("<f4", rows * cols, f"{what} ({rows} x {cols} float32)")
        return flat.reshape(cols, rows).T  # column-major storage

    def cvmat(self, what: str) -> np.ndarray:
        """A ``cv::Mat`` (class version 0): rows, cols, type, continuous, row-major data."""
        rows = self.i32(f"{what} rows")
        cols = self.i32(f"{what} cols")
        typ = self.i32(f"{what} type")
        self.boolean(f"{what} continuous flag")
        if rows < 0 or cols < 0:
            raise FileFormatError(self.path, f"{what}: negative size {rows} x {cols}")
        dt = {5: "<f4", 6: "<f8"}.get(typ)
        if dt is None:
            raise FileFormatError(self.path, f"{what}: cv::Mat type {typ}: expected 5 (CV_32F) "
                                  "or 6 (CV_64F)")
        flat = self.array(dt, rows * cols, f"{what} ({rows} x {cols} cv::Mat)")
        return flat.reshape(rows, cols).astype(np.float32)

    def vector(self, what: str, cv: bool = False) -> np.ndarray:
        m = self.cvmat(what) if cv else self.matrix(what)
        if m.size and m.shape[1] != 1:
            raise FileFormatError(self.path, f"{what}: expected a column vector, got {m.shape}")
        return m.reshape(-1)

    def triangles(self, what: str) -> np.ndarray:
        n = self.count(12, what)
        return self.array("<i4", 3 * n, what).reshape(n, 3)

    def done(self) -> None:
        if self.pos != len(self.data):
            raise FileFormatError(
                self.path, f"{len(self.data) - self.pos} unexpected bytes after the data "
                f"(ends at byte {self.pos}; corrupt, or not this kind of file)"
            )


def _pca(r: _Cereal, what: str, cv: bool = False) -> EosPcaModel:
    matrix = r.cvmat if cv else r.matrix
    mean = r.vector(f"{what} mean", cv)
    basis = matrix(f"{what} basis")
    dims = r.peek_dims()
    if cv or dims == basis.shape:
        # older layouts (class version 0 always): rescaled basis, then the orthonormal one;
        # the next field is otherwise the eigenvalue vector (K x 1), never of the basis' size
        basis = matrix(f"{what} orthonormal basis")
    eig = r.vector(f"{what} eigenvalues", cv)
    tri = r.triangles(f"{what} triangles")
    n3 = mean.size
    if basis.size and basis.shape[0] != n3:
        raise FileFormatError(
            r.path, f"{what}: basis has {basis.shape[0]} rows, expected {n3} (the mean's length)"
        )
    if eig.size != (basis.shape[1] if basis.size else 0):
        raise FileFormatError(
            r.path, f"{what}: {eig.size} eigenvalues for {basis.shape[1]} basis columns"
        )
    if tri.size and n3 and (tri.min() < 0 or tri.max() >= n3 // 3):
        raise FileFormatError(
            r.path, f"{what}: triangle vertex ids [{tri.min()}, {tri.max()}] outside "
            f"[0, {n3 // 3})"
        )
    return EosPcaModel(mean, basis, eig, tri)


def _blendshapes(r: _Cereal, what: str) -> Blendshapes:
    n = r.count(16, what)
    names, defs = [], []
    for i in range(n):
        names.append(r.string(f"{what} {i} name"))
        defs.append(r.vector(f"{what} {i} ({names[-1]!r}) deformation"))
    sizes = {d.size for d in defs}
    if len(sizes) > 1 or (sizes and next(iter(sizes)) % 3):
        raise FileFormatError(r.path, f"{what}: deformation lengths {sorted(sizes)} differ or "
                              "are not multiples of 3")
    offsets = np.stack(defs).reshape(n, -1, 3) if n else np.zeros((0, 0, 3))
    if not np.isfinite(offsets).all():
        raise FileFormatError(r.path, f"{what}: NaN/inf in the deformations")
    try:
        return Blendshapes(tuple(names), offsets.astype(np.float64))
    except HeadreconError as exc:
        raise FileFormatError(r.path, f"{what}: {exc}") from exc


def read_eos_model(path: str | os.PathLike[str]) -> EosMorphableModel:
    """Read an eos ``MorphableModel`` cereal file (class versions 0-4), as stored."""
    path = Path(path)
    r = _Cereal(path, _read_bytes(path))
    version = r.u32("class version")
    if not 0 <= version <= 4:
        raise FileFormatError(
            path, f"expected eos MorphableModel class version 0..4, got {version} "
            "(not an eos model file?)"
        )
    cv = version == 0
    shape = _pca(r, "shape model", cv)
    color = _pca(r, "colour model", cv)
    expression = None
    if version >= 2 and not r.boolean("expression model is-empty flag"):
        index = r.i32("expression model variant index")
        if index == 0:
            expression = _pca(r, "expression PCA model")
        elif index == 1:
            expression = _blendshapes(r, "expression blendshapes")
        else:
            raise FileFormatError(path, f"expression model: variant index {index}, expected 0/1")
    landmarks = None
    if version >= 3 and not r.boolean("landmark definitions is-empty flag"):
        n = r.count(12, "landmark definitions")
        landmarks = {}
        for _ in range(n):
            key = r.string("landmark name")
            landmarks[key] = r.i32(f"landmark {key!r} vertex")
    tc_type = "<f4" if cv else "<f8"  # cv::Vec2f pairs in class version 0
    n_tc = r.count(2 * np.dtype(tc_type).itemsize, "texture coordinates")
    tc = r.array(tc_type, 2 * n_tc, "texture coordinates").reshape(n_tc, 2).astype(np.float64)
    tex_tri = r.triangles("texture triangles") if version >= 4 else None
    r.done()
    if shape.is_empty:
        raise FileFormatError(path, "shape model is empty")
    for name, arr in (("shape mean", shape.mean), ("shape basis", shape.basis),
                      ("eigenvalues", shape.eigenvalues), ("texture coordinates", tc)):
        if not np.isfinite(arr).all():
            raise FileFormatError(path, f"{name}: NaN/inf values")
    return EosMorphableModel(version, shape, color, expression, landmarks, tc, tex_tri)


def read_eos_blendshapes(path: str | os.PathLike[str]) -> Blendshapes:
    """Read an eos blendshapes file (``vector<Blendshape>``) as offsets ``(E, N, 3)``."""
    path = Path(path)
    r = _Cereal(path, _read_bytes(path))
    bs = _blendshapes(r, "blendshapes")
    r.done()
    if bs.n_expressions == 0:
        raise FileFormatError(path, "expected at least one blendshape, got none")
    return bs


def read_ibug_to_sfm(path: str | os.PathLike[str], n_vertices: int | None = None) -> dict:
    """``ibug_to_sfm.txt`` as {iBUG index (1-based): vertex id}."""
    path = Path(path)
    try:
        doc = tomllib.loads(_read_bytes(path).decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise FileFormatError(path, f"not valid TOML ({exc})") from None
    table = doc.get("landmark_mappings")
    if not isinstance(table, dict):
        raise FileFormatError(path, "expected a [landmark_mappings] table")
    out = {}
    for k, v in table.items():
        try:
            i = int(k)
        except ValueError:
            raise FileFormatError(path, f"landmark key {k!r}: expected an iBUG number") from None
        if not 1 <= i <= 68 or not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise FileFormatError(path, f"landmark {k} = {v!r}: expected 1..68 = vertex id")
        if n_vertices is not None and v >= n_vertices:
            raise FileFormatError(path, f"landmark {k} = {v}: vertex id >= {n_vertices}")
        out[i] = v
    return dict(sorted(out.items()))


def read_sfm_contours(path: str | os.PathLike[str], n_vertices: int | None = None) -> dict:
    """``sfm_model_contours.json`` as {"right": [ids], "left": [ids]}."""
    path = Path(path)
    try:
        doc = json.loads(_read_bytes(path).decode("utf-8"))
        c = doc["model_contour"]
        out = {"right": [int(i) for i in c["right_contour"]],
               "left": [int(i) for i in c["left_contour"]]}
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise FileFormatError(path, f"expected {{'model_contour': {{'right_contour': [...], "
                              f"'left_contour': [...]}}}} ({type(exc).__name__}: {exc})") from None
    for side, ids in out.items():
        if ids and (min(ids) < 0 or (n_vertices is not None and max(ids) >= n_vertices)):
            raise FileFormatError(path, f"{side} contour: vertex ids outside [0, {n_vertices})")
    return out


def load_sfm(
    path: str | os.PathLike[str],
    *,
    blendshapes: str | os.PathLike[str] | None = None,
    landmarks: str | os.PathLike[str] | None = None,
    contours: str | os.PathLike[str] | None = None,
) -> Model:
    """Import a Surrey Face Model / eos model.

    Args:
        path: a folder holding ``sfm_shape_3448.bin`` (and optionally
            ``expression_blendshapes_3448.bin``, ``ibug_to_sfm.txt``,
            ``sfm_model_contours.json``, used when present), or a model ``.bin`` itself.
        blendshapes, landmarks, contours: explicit paths (override the folder's files).

    Returns:
        The model in mm: identity PCA (orthonormal basis, eigenvalues as variances),
        expressions (the blendshapes file, or the model's own expression part), landmarks
        ``ibug01``.. for the mapped ones plus contour landmarks, region ``face`` = all.
    """
    p = Path(path).expanduser()
    if p.is_dir():
        folder, bin_path = p, p / SFM_SHAPE
        if not bin_path.is_file():
            cands = sorted(p.glob("*.bin"))
            cands = [c for c in cands if "blendshape" not in c.name]
            if len(cands) != 1:
                raise ModelNotFoundError(f"{p}: expected {SFM_SHAPE} (or one model .bin) in it")
            bin_path = cands[0]
        blendshapes = blendshapes or (folder / SFM_BLENDSHAPES if (folder / SFM_BLENDSHAPES)
                                      .is_file() else None)
        landmarks = landmarks or (folder / SFM_LANDMARKS if (folder / SFM_LANDMARKS).is_file()
                                  else None)
        contours = contours or (folder / SFM_CONTOURS if (folder / SFM_CONTOURS).is_file()
                                else None)
    elif p.is_file():
        bin_path = p
    else:
        raise ModelNotFoundError(f"{p}: no such file or folder")

    em = read_eos_model(bin_path)
    mean = em.shape.mean.astype(np.float64).reshape(-1, 3)
    n = len(mean)
    faces = em.shape.triangles.astype(np.int64)
    shape, facts = pca_from_basis(
        bin_path, mean, em.shape.basis.astype(np.float64),
        em.shape.eigenvalues.astype(np.float64), faces, what="shape model basis",
    )
    extra: dict = {"eos_class_version": em.version, **facts}
    expressions = None
    if blendshapes is not None:
        expressions = read_eos_blendshapes(blendshapes)
        if expressions.n_vertices != n:
            raise FileFormatError(
                blendshapes, f"expected deformations for {n} vertices (as {bin_path.name}), "
                f"got {expressions.n_vertices}"
            )
        extra["expression_weights"] = "eos blendshape weights (0 = neutral, ~1 = full)"
    elif isinstance(em.expression, Blendshapes):
        expressions = em.expression
    elif isinstance(em.expression, EosPcaModel):
        e = em.expression
        if e.mean.size != 3 * n:
            raise FileFormatError(bin_path, f"expression PCA model: expected a mean of {3 * n} "
                                  f"values (as the shape model), got {e.mean.size}")
        scaled = e.basis.astype(np.float64) * np.sqrt(np.maximum(e.eigenvalues, 0))[None, :]
        names = tuple(f"expression_pca_{i:03d}" for i in range(scaled.shape[1]))
        expressions = Blendshapes(names, scaled.T.reshape(len(names), n, 3))
        shape = PCAModel(mean + e.mean.reshape(-1, 3), shape.basis, shape.variances, faces)
        extra["expression_weights"] = ("standard-normal PCA coefficients (expression PCA; its "
                                       "mean is added to the identity mean)")

    lm_items: list[tuple[str, int]] = []
    if landmarks is not None:
        for i, v in read_ibug_to_sfm(landmarks, n).items():
            lm_items.append((ibug_name(i), v))
    elif em.landmark_definitions:
        lm_items.extend(sorted(em.landmark_definitions.items()))
    if contours is not None:
        c = read_sfm_contours(contours, n)
        extra["contours"] = c
        for side in ("right", "left"):
            lm_items.extend((f"contour_{side}_{j + 1:02d}", v) for j, v in enumerate(c[side]))

    uv = uv_faces = None
    tc = em.texture_coordinates
    if len(tc):
        tc = np.stack([tc[:, 0], 1.0 - tc[:, 1]], axis=1)  # eos top-left -> bottom-left origin
        if em.texture_triangles is not None and len(em.texture_triangles) == len(faces):
            uv, uv_faces = tc, em.texture_triangles.astype(np.int64)
        elif len(tc) == n:
            uv, uv_faces = tc, faces
    try:
        return Model(
            shape=shape,
            expressions=expressions,
            landmarks=LandmarkSet.from_vertex_ids(lm_items),
            regions={"face": np.arange(n)},
            uv=uv,
            uv_faces=uv_faces,
            info=ModelInfo(
                source_id=files_source_id(
                    "sfm", IMPORTER_VERSION,
                    [q for q in (bin_path, blendshapes, landmarks, contours) if q is not None]),
                name=bin_path.stem,
                source_format="sfm",
                licence="non-commercial (Surrey Face Model)",
                provenance=(f"Surrey Face Model / eos cereal model {bin_path.name} (github.com/"
                            f"patrikhuber/eos, share/), imported by headrecon from {bin_path}"),
                extra=extra,
            ),
        )
    except HeadreconError as exc:
        raise FileFormatError(bin_path, f"inconsistent model: {exc}") from exc


# ---------------------------------------------------------------------------------- writing
class _Out:
    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def pack(self, fmt: str, *v) -> None:
        self.parts.append(struct.pack(fmt, *v))

    def present(self, value: object) -> bool:
        """Write the byte eos puts before an optional field (1: absent, 0: present) and
        say whether ``value`` follows."""
        self.pack("<B", value is None)
        return value is not None

    def matrix(self, m: np.ndarray) -> None:
        m = np.asarray(m, dtype="<f4")
        m = m.reshape(-1, 1) if m.ndim == 1 else m
        self.pack("<ii", m.shape[0], m.shape[1])
        self.parts.append(np.asfortranarray(m).T.tobytes())  # column-major

    def triangles(self, t: np.ndarray) -> None:
        t = np.asarray(t, dtype="<i4").reshape(-1, 3)
        self.pack("<Q", len(t))
        self.parts.append(t.tobytes())

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.pack("<Q", len(b))
        self.parts.append(b)

    def pca(self, p: EosPcaModel) -> None:
        self.matrix(p.mean)
        self.matrix(p.basis if p.basis.size else np.zeros((0, 0)))
        self.matrix(p.eigenvalues)
        self.triangles(p.triangles)

    def blendshapes(self, b: Blendshapes) -> None:
        self.pack("<Q", b.n_expressions)
        for name, off in zip(b.names, b.offsets, strict=True):
            self.string(name)
            self.matrix(off.reshape(-1))


def empty_pca() -> EosPcaModel:
    """An empty eos ``PcaModel`` (what eos stores for a missing colour model)."""
    return EosPcaModel(np.zeros(0, np.float32), np.zeros((0, 0), np.float32),
                       np.zeros(0, np.float32), np.zeros((0, 3), np.int32))


def write_eos_model(model: EosMorphableModel, path: str | os.PathLike[str]) -> Path:
    """Write an eos ``MorphableModel`` cereal file (class ``model.version``), atomically.

    Values are stored as eos stores them (float32 matrices); fields newer than the
    version are not written.
    """
    if not 1 <= model.version <= 4:
        raise HeadreconError(f"version: expected 1..4, got {model.version}")
    o = _Out()
    o.pack("<I", model.version)
    o.pca(model.shape)
    o.pca(model.color)
    if model.version >= 2 and o.present(model.expression):
        if isinstance(model.expression, EosPcaModel):
            o.pack("<i", 0)
            o.pca(model.expression)
        else:
            o.pack("<i", 1)
            o.blendshapes(model.expression)
    if model.version >= 3 and o.present(model.landmark_definitions):
        o.pack("<Q", len(model.landmark_definitions))
        for k, v in model.landmark_definitions.items():
            o.string(k)
            o.pack("<i", v)
    tc = np.asarray(model.texture_coordinates, dtype="<f8").reshape(-1, 2)
    o.pack("<Q", len(tc))
    o.parts.append(tc.tobytes())
    if model.version >= 4:
        tt = model.texture_triangles
        o.triangles(np.zeros((0, 3)) if tt is None else tt)
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(o.parts))
    return Path(path)


def write_eos_blendshapes(blendshapes: Blendshapes, path: str | os.PathLike[str]) -> Path:
    """Write blendshapes as an eos ``vector<Blendshape>`` cereal file, atomically."""
    o = _Out()
    o.blendshapes(blendshapes)
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"".join(o.parts))
    return Path(path)


def _vertex_landmarks(model: Model) -> tuple[dict[str, int], list[str]]:
    """Landmarks that sit exactly on a vertex (eos stores vertex ids), and the others."""
    lm = model.landmarks
    out, skipped = {}, []
    for name, tri, w in zip(lm.names, lm.triangles, lm.weights, strict=True):
        j = int(np.argmax(w))
        if np.isclose(w[j], 1.0, atol=1e-12) and np.allclose(np.delete(w, j), 0.0, atol=1e-12):
            out[name] = int(tri[j])
        else:
            skipped.append(name)
    return out, skipped


def eos_from_model(model: Model, *, version: int = 4) -> EosMorphableModel:
    """The eos ``MorphableModel`` holding ``model`` (float32, as eos stores it).

    * shape: mean, orthonormal basis, variances as eigenvalues, faces as triangles;
    * colour: empty (headrecon models have none);
    * expressions (version >= 2): the blendshapes, as eos ``Blendshapes``;
    * landmark definitions (version >= 3): the landmarks that lie on a vertex (weight 1),
      by name; landmarks inside a triangle are left out (logged: eos stores vertex ids);
    * texture coordinates: ``uv`` with ``v -> 1 - v`` (eos' origin is top-left); per vertex
      when ``uv_faces`` equals the faces, otherwise with ``uv_faces`` as texture triangles
      (version 4 only; refused for older versions).
    """
    if not 1 <= version <= 4:
        raise HeadreconError(f"version: expected an eos class version 1..4, got {version}")
    s = model.shape
    shape = EosPcaModel(
        s.mean.reshape(-1).astype(np.float32), s.basis.astype(np.float32),
        s.variances.astype(np.float32), s.faces.astype(np.int32),
    )
    expression = None
    if model.expressions is not None:
        if version < 2:
            raise HeadreconError("eos class version 1 has no expression model; the model has "
                                 f"{model.expressions.n_expressions} expressions (use >= 2)")
        expression = Blendshapes(model.expressions.names,
                                 model.expressions.offsets.astype(np.float32))
    landmarks = None
    if version >= 3 and len(model.landmarks):
        landmarks, skipped = _vertex_landmarks(model)
        if skipped:
            log.info("eos landmark definitions are vertex ids: %d landmarks inside triangles "
                     "not written (%s)", len(skipped), ", ".join(skipped[:5]))
    tc = np.zeros((0, 2))
    tex_tri = None
    if model.uv is not None:
        tc = np.stack([model.uv[:, 0], 1.0 - model.uv[:, 1]], axis=1)  # bottom- to top-left
        same = (model.uv_faces is None or np.array_equal(model.uv_faces, s.faces))
        if same and len(tc) != s.n_vertices:
            raise HeadreconError(f"uv: expected one per vertex ({s.n_vertices}), got {len(tc)}")
        if not same:
            if version < 4:
                raise HeadreconError("uv: per-face texture triangles need eos class version 4")
            tex_tri = model.uv_faces.astype(np.int32)
    if version >= 4 and tex_tri is None:
        tex_tri = np.zeros((0, 3), np.int32)
    return EosMorphableModel(version, shape, empty_pca(), expression, landmarks, tc, tex_tri)


def save_eos(model: Model, path: str | os.PathLike[str], *, version: int = 4) -> Path:
    """Write ``model`` as an eos ``MorphableModel`` ``.bin`` (see :func:`eos_from_model`),
    atomically. eos-py loads it with ``eos.morphablemodel.load_model``; values are float32
    (eos' storage type)."""
    return write_eos_model(eos_from_model(model, version=version), path)
