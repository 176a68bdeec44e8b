"""A complete morphable model as data: identity PCA, expressions, landmarks, regions.

:class:`Model` is what loaders return and what ``headrecon.io.save_model`` writes. It is an
immutable numpy value; :class:`headrecon.morphable.MorphableModel` turns it into a torch
layer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import numpy as np

from ._validate import as_array
from .blendshapes import Blendshapes
from .errors import InvalidInputError, TopologyError
from .landmarks import LandmarkSet
from .mesh import Mesh
from .pca import PCAModel

__all__ = ["Model", "ModelInfo", "STANDARD_REGIONS", "ShapeProbe", "model_digest"]

# Region names with a fixed meaning across templates (docs/conventions.md).
STANDARD_REGIONS = ("face", "cranium", "ears", "neck")


@dataclass(frozen=True)
class ModelInfo:
    """Descriptive metadata carried with a model.

    Attributes:
        name: short name, e.g. ``"ict-facekit"``.
        source_format: the format it was imported from (``"native"``, ``"ict-facekit"``...).
        units: always ``"mm"`` inside headrecon; kept so files say so.
        licence: the licence of the data the model was built from.
        provenance: where it came from and how it was made.
        extra: any further JSON-serialisable facts (build parameters, ...).
        source_id: the declared provenance that keys everything built for the model
            (:mod:`headrecon.provenance`): ``"<importer>@<version>:<hex>"`` over the source
            files' SHA-256, or ``"<recipe>@<version>:<hex>"`` for a built model; empty
            when undeclared.
    """

    name: str = "unnamed"
    source_format: str = "native"
    units: str = "mm"
    licence: str = "unknown"
    provenance: str = ""
    extra: Mapping[str, object] = field(default_factory=dict)
    source_id: str = ""

    def to_dict(self) -> dict:
        return {
            "source_id": self.source_id,
            "name": self.name,
            "source_format": self.source_format,
            "units": self.units,
            "licence": self.licence,
            "provenance": self.provenance,
            "extra": dict(self.extra),
        }


@dataclass(frozen=True, eq=False)
class Model:
    """Identity PCA + optional expression blendshapes on one template.

    Attributes:
        shape: the identity model (mean, basis, variances, faces).
        expressions: blendshapes on the same vertices, or ``None``.
        landmarks: named surface points on the template.
        regions: name -> sorted unique (R,) int64 vertex ids (``face``, ``cranium``,
            ``ears``, ``neck`` where known, plus model-specific ones).
        uv, uv_faces: optional texture coordinates (T, 2) and per-face indices (F, 3).
        info: metadata.
    """

    shape: PCAModel
    expressions: Blendshapes | None = None
    landmarks: LandmarkSet = field(default_factory=LandmarkSet.empty)
    regions: Mapping[str, np.ndarray] = field(default_factory=dict)
    uv: np.ndarray | None = None
    uv_faces: np.ndarray | None = None
    info: ModelInfo = field(default_factory=ModelInfo)

    def __post_init__(self) -> None:
        n = self.shape.n_vertices
        if self.expressions is not None and self.expressions.n_vertices != n:
            raise TopologyError(
                f"expressions: expected offsets for {n} vertices, "
                f"got {self.expressions.n_vertices}"
            )
        self.landmarks.check_vertices(n)
        regions = {}
        for name, ids in self.regions.items():
            ids = as_array(ids, f"region {name!r}", shape=(None,), dtype=np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= n):
                raise InvalidInputError(f"region {name!r}: vertex ids outside [0, {n})")
            ids = np.unique(ids)
            ids.setflags(write=False)
            regions[str(name)] = ids
        object.__setattr__(self, "regions", MappingProxyType(regions))
        if self.uv is not None:
            # Mesh validates uv against faces.
            Mesh(self.shape.mean, self.shape.faces, uv=self.uv, uv_faces=self.uv_faces)

    # ------------------------------------------------------------------ views
    @property
    def n_vertices(self) -> int:
        return self.shape.n_vertices

    @property
    def faces(self) -> np.ndarray:
        return self.shape.faces

    @property
    def expression_names(self) -> tuple[str, ...]:
        return () if self.expressions is None else self.expressions.names

    @property
    def template(self) -> Mesh:
        """The mean shape as a mesh."""
        return Mesh(self.shape.mean, self.shape.faces, uv=self.uv, uv_faces=self.uv_faces)

    def mesh(self, vertices: np.ndarray) -> Mesh:
        """A mesh with this model's topology and the given (V, 3) vertices."""
        return self.template.with_vertices(vertices)

    def region(self, name: str) -> np.ndarray:
        """(R,) vertex ids of a region."""
        try:
            return self.regions[name]
        except KeyError:
            have = ", ".join(sorted(self.regions)) or "none"
            raise InvalidInputError(f"region {name!r}: not defined (have {have})") from None

    def region_mask(self, name: str) -> np.ndarray:
        """(V,) bool mask of a region."""
        mask = np.zeros(self.n_vertices, dtype=bool)
        mask[self.region(name)] = True
        return mask

    def instance(self, identity: object, expression: object | None = None) -> np.ndarray:
        """Vertices (V, 3) or (N, V, 3) for identity (standard-normal) and expression weights."""
        x = self.shape.instance(identity)
        if expression is not None:
            if self.expressions is None:
                raise InvalidInputError("expression: this model has no expressions")
            x = self.expressions.apply(x, expression)
        return x

    def digest(self) -> str:
        """A short digest of the float64 arrays of this model (see :func:`model_digest`).
        It changes with the BLAS thread count and the CPU that computed them, so nothing
        is keyed by it: artifacts are keyed by the declared ``info.source_id``
        (:mod:`headrecon.artifacts`); files record it for information only."""
        return model_digest(self)

    # ------------------------------------------------------------------ new models
    def replace(self, **changes) -> Model:
        return replace(self, **changes)

    def marginal(self, vertex_ids: object, name: str | None = None) -> Model:
        """The model restricted to ``vertex_ids`` (identity re-orthonormalised, see
        :meth:`PCAModel.marginal`); landmarks and regions are re-indexed, those that leave
        the subset are dropped. UVs are dropped."""
        ids = as_array(vertex_ids, "vertex_ids", shape=(None,), dtype=np.int64)
        lookup = np.full(self.n_vertices, -1, dtype=np.int64)
        lookup[ids] = np.arange(len(ids))
        regions = {}
        for k, r in self.regions.items():
            sub = lookup[r]
            sub = sub[sub >= 0]
            if sub.size:
                regions[k] = sub
        info = replace(self.info, name=name or f"{self.info.name}-marginal")
        if self.info.source_id:
            import hashlib

            from .provenance import recipe_source_id

            h = hashlib.sha256(np.ascontiguousarray(ids, dtype=np.int64).tobytes())
            info = replace(info, source_id=recipe_source_id(
                "marginal", "1", {"vertex_ids_sha256": h.hexdigest()},
                [self.info.source_id]))
        return Model(
            shape=self.shape.marginal(ids),
            expressions=None if self.expressions is None else self.expressions.marginal(ids),
            landmarks=self.landmarks.remap(lookup),
            regions=regions,
            info=info,
        )

    def summary(self) -> dict:
        """Facts for ``headrecon models info``."""
        s = self.shape
        evr = s.explained_variance_ratio()
        lm_groups: dict[str, int] = {}
        for n in self.landmarks.names:
            key = "ibug" if n.startswith("ibug") else n.rsplit("_", 1)[0]
            lm_groups[key] = lm_groups.get(key, 0) + 1
        return {
            "name": self.info.name,
            "source_format": self.info.source_format,
            "units": self.info.units,
            "licence": self.info.licence,
            "vertices": s.n_vertices,
            "faces": int(len(s.faces)),
            "components": s.n_components,
            "expressions": len(self.expression_names),
            "expression_names": list(self.expression_names),
            "landmarks": len(self.landmarks),
            "landmark_groups": lm_groups,
            "regions": {k: int(len(v)) for k, v in self.regions.items()},
            **_vertex_sd(s),
            "explained_variance_ratio": {
                str(k): float(evr[k - 1]) for k in (1, 5, 10, 20, 40, 60, 100) if k <= len(evr)
            },
            "bbox_mm": [float(x) for x in (s.mean.max(0) - s.mean.min(0))],
            "has_uv": self.uv is not None,
            "provenance": self.info.provenance,
            "source_id": self.info.source_id,
        }


def _vertex_sd(s: PCAModel, first: int = 5) -> dict:
    """Standard deviations a person can read, mm: how far a vertex moves at one sd.

    ``mode_vertex_sd_mm``: for each of the first modes, the RMS over vertices and the
    largest per-vertex displacement at +1 sd (``sqrt(lambda_k) * ||u_k[v]||``);
    ``vertex_sd_mm``: each vertex's total standard deviation (the square root of the
    trace of its 3x3 covariance, all modes), RMS over vertices and max. (A mode's
    ``sqrt(lambda_k)`` alone is the norm over all vertices together: it grows with the
    vertex count and is no distance on the head.)"""
    k = min(first, s.n_components)
    per = np.linalg.norm(s.basis.reshape(s.n_vertices, 3, -1), axis=1)  # (V, K)
    disp = per * s.std  # (V, K) mm at +1 sd
    total = np.sqrt((disp ** 2).sum(1))
    return {
        "mode_vertex_sd_mm": [{"rms": float(np.sqrt((disp[:, j] ** 2).mean())),
                               "max": float(disp[:, j].max())} for j in range(k)],
        "vertex_sd_mm": {"rms": float(np.sqrt((total ** 2).mean())),
                         "max": float(total.max(initial=0.0))},
    }


def model_digest(model: Model) -> str:
    """16 hex digits of SHA-1 over the identity PCA (mean, basis, variances, float64),
    the regions (names and ids) and the landmarks (names, triangles, weights).

    Expressions, UVs and metadata are not part of it: what is keyed by it (the head
    regressor, dense landmark maps) depends on the identity shape space, the regions and
    the landmarks only.
    """
    import hashlib

    h = hashlib.sha1()
    s = model.shape
    for a in (s.mean, s.basis, s.variances):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    hash_regions_and_landmarks(h, model)
    return h.hexdigest()[:16]


def hash_regions_and_landmarks(h, model: Model, landmarks: LandmarkSet | None = None) -> None:
    """Feed a model's regions (names, ids) and landmarks (names, triangles, weights; or
    those of ``landmarks`` instead) to the hashlib object ``h`` (the part every model
    digest shares)."""
    for name, ids in sorted(model.regions.items()):
        h.update(name.encode())
        h.update(np.ascontiguousarray(ids, dtype=np.int64).tobytes())
    lm = model.landmarks if landmarks is None else landmarks
    h.update("\0".join(lm.names).encode())
    h.update(np.ascontiguousarray(lm.triangles, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(lm.weights, dtype=np.float64).tobytes())


#: Vertices of a :class:`ShapeProbe` (evenly spaced over the vertex ids) and its tolerance.
PROBE_VERTICES = 24
PROBE_ATOL_MM = 1e-3


def probe_rows(n_vertices: int, count: int = PROBE_VERTICES) -> tuple[np.ndarray, np.ndarray]:
    """``count`` vertex ids evenly spread over ``0..n_vertices-1`` (unique) and their rows
    ``3i, 3i+1, 3i+2`` in a flattened (3V, k) basis."""
    ids = np.unique(np.linspace(0, n_vertices - 1, count).round().astype(np.int64))
    return ids, (3 * ids[:, None] + np.arange(3)).ravel()


@dataclass(frozen=True, eq=False)
class ShapeProbe:
    """A model's identity as derived data needs it, read with a tolerance.

    :func:`model_digest` hashes the float64 bytes, so a model rebuilt on another CPU — the
    synthetic default is built from code on first use, and numpy's and torch's SIMD
    kernels round differently on AVX2 and AVX-512 — gets another digest although it is the
    same model to 1e-7 (measured: the head model's residual variance on 240 population
    heads agreed with the shipped calibration's to 6e-8, relative). Artifacts are found by
    the model's declared source id (:mod:`headrecon.artifacts`); those built from the
    model's geometry (dense maps, noise calibrations, regressors) carry a probe, checked
    when they are loaded: a mismatch is an error, never a fallback.

    Attributes:
        structure: 16 hex digits of SHA-1 over the integers: vertex count, triangles,
            regions (names, ids), landmark names and triangles, and the number of modes
            when the probe has them. Compared exactly.
        values: (P,) float64, mm: the mean at :data:`PROBE_VERTICES` vertices spread over
            the ids, the landmarks on the mean and, with modes, the scaled basis
            (``basis · std``) at those vertices — each mode's sign and size. Compared
            within :data:`PROBE_ATOL_MM`.
    """

    structure: str
    values: np.ndarray

    @classmethod
    def of(cls, model: Model, *, modes: bool, landmarks: LandmarkSet | None = None
           ) -> ShapeProbe:
        """The probe of ``model`` (``landmarks``: the landmarks it covers, default all)."""
        import hashlib

        s = model.shape
        lm = model.landmarks if landmarks is None else landmarks
        h = hashlib.sha1(b"shape-probe/1")
        h.update(np.int64(model.n_vertices).tobytes())
        h.update(np.ascontiguousarray(model.faces, dtype=np.int64).tobytes())
        for name, ids in sorted(model.regions.items()):
            h.update(name.encode())
            h.update(np.ascontiguousarray(ids, dtype=np.int64).tobytes())
        h.update("\0".join(lm.names).encode())
        h.update(np.ascontiguousarray(lm.triangles, dtype=np.int64).tobytes())
        ids, rows = probe_rows(model.n_vertices)
        parts = [s.mean[ids].ravel(), lm.positions(s.mean).ravel()]
        if modes:
            h.update(np.int64(s.n_components).tobytes())
            parts.append((s.basis[rows] * s.std).ravel())
        return cls(h.hexdigest()[:16], np.concatenate(parts).astype(np.float64))

    def matches(self, other: ShapeProbe | None, atol_mm: float = PROBE_ATOL_MM) -> bool:
        """Same structure and every value within ``atol_mm``."""
        return (other is not None and self.structure == other.structure
                and self.values.shape == other.values.shape
                and bool(np.abs(self.values - other.values).max(initial=0.0) <= atol_mm))

    def to_arrays(self) -> dict:
        """``{"probe": values, "probe_structure": the structure as bytes}`` for an .npz."""
        return {"probe": self.values,
                "probe_structure": np.frombuffer(self.structure.encode(), np.uint8)}

    @classmethod
    def from_arrays(cls, arrays: Mapping) -> ShapeProbe | None:
        """The probe stored by :meth:`to_arrays` in ``arrays``, or ``None`` (older files)."""
        if "probe" not in arrays or "probe_structure" not in arrays:
            return None
        return cls(bytes(arrays["probe_structure"]).decode(),
                   np.asarray(arrays["probe"], dtype=np.float64))
