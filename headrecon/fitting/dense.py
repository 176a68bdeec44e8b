"""Dense correspondence: the detector's 468 face-mesh points on a model's surface.

The landmarker (:mod:`headrecon.landmarks2d`) outputs MediaPipe's 468-point face mesh for
every face; a :class:`DenseMap` says where each of those points lies on a model's template
(triangle + barycentric weights, like every :class:`~headrecon.LandmarkSet`) and how far
the detector's point scatters around it (a 2D covariance per point, in units of the face
size), so a fitter can weigh every point by its measured noise (Wood et al., "3D Face
Reconstruction with Dense Landmarks", ECCV 2022, fit 703 dense landmarks with per-point
uncertainty).

A map is built once per model and keyed by :meth:`headrecon.Model.digest`:

1. :func:`initial_dense_map`: MediaPipe's canonical face mesh (468 vertices, vertex *i* =
   face-mesh point *i*; committed as ``headrecon/data/mediapipe/canonical_face_mesh.npz``,
   Apache-2.0) is similarity-aligned to the model mean on the iBUG-68 points both carry
   (Umeyama 1991), registered onto the mean's face by optimal-step NICP (Amberg et al.,
   CVPR 2007; :func:`headrecon.registration.nricp`), and each registered vertex is snapped
   to its closest point on the surface. Points farther than
   :attr:`DenseMapConfig.max_distance` from the surface, or whose closest point lies on the
   border of the model's face coverage (the surface made of the triangles touching
   ``coverage_region``), are dropped and counted.
2. :func:`refine_dense_map`: on N calibration renders of model samples with known geometry
   and camera (:class:`DenseObservations`), each detection is back-projected onto the
   known mesh (the front-most triangle under the pixel, perspective-correct barycentrics),
   carried to the mean shape through its (triangle, barycentric), and the per-point
   geometric median over renders (then that of the inliers, over the renders where the
   estimate is visible) is snapped back to the mean surface; a local search then takes
   the nearby surface point with the smallest robust reprojection error. The detector's
   conventions are absorbed this way (e.g. where it puts the nose-ridge points). Then the
   refined point is reprojected into every render and the
   2D residuals, divided by each render's :func:`dense_face_size`, give a robust
   covariance per point (trimmed at the 99 % χ²₂ quantile, with the consistency factor of
   a truncated Gaussian). Measured (docs/fitting.md): the face oval carries the largest
   covariances, elongated along the outline on the synthetic face, ICT-FaceKit and the
   Surrey model (the detector slides them), across it on the coarse synthetic head.
3. :func:`dense_map_for`: the refined map of the model's declared source id and the
   detector in the artifact store (:mod:`headrecon.artifacts`; the cache's, then the
   shipped ``headrecon/data/artifacts/dense-map/``), its shape probe checked on loading,
   else the initial map (built once into the store and returned, with a warning saying
   it is unrefined).

The render + detect side that produces :class:`DenseObservations` lives at the edge
(:mod:`headrecon.render.calibration`, CLI ``headrecon models dense-map``).

Frames and units: vertices in mm in the model frame; cameras in the OpenCV convention
(``x_cam = R x + t``, pixels ``K x_cam / z``); covariances in ``face_size²`` where
``face_size`` is :func:`dense_face_size` of the render's 468 detected points (px).
"""

from __future__ import annotations

import json
import logging
import math
import os
import zipfile
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .._validate import as_array
from ..errors import FileFormatError, InvalidInputError, MissingArtifactError, ShapeMismatchError
from ..landmarks import IBUG68, LandmarkSet
from ..landmarks2d.landmarker import (
    LANDMARKER_MODELS,
    SINGLE_PASS_KEY,
    default_points_key,
    points_key_of,
)
from ..landmarks2d.maps import canonical_face_mesh, mesh_to_ibug68_indices
from ..mesh import Mesh
from ..model import Model, ShapeProbe, hash_regions_and_landmarks
from ..registration import (
    NICPConfig,
    OpenBoundary,
    SurfaceIndex,
    geometric_median,
    nricp,
    procrustes,
)

__all__ = [
    "DENSE_GROUPS",
    "DENSE_POINTS",
    "DEFAULT_SIGMA",
    "DenseMap",
    "DenseMapConfig",
    "dense_map_command",
    "DenseObservations",
    "DenseResiduals",
    "LEGACY_DETECTOR",
    "RefineConfig",
    "canonical_face_mesh",
    "coverage_faces",
    "dense_face_size",
    "dense_map_for",
    "dense_map_for_landmarker",
    "dense_name",
    "dense_residuals",
    "find_refined_map",
    "refined_settings",
    "store_refined_map",
    "initial_dense_map",
    "mean_digest",
    "mean_probe",
    "refine_dense_map",
    "robust_covariance",
]

log = logging.getLogger(__name__)

DENSE_POINTS = 468
"""Points of MediaPipe's face mesh (the 478-point attention model's first 468 are these)."""

DEFAULT_SIGMA = 0.02
"""Standard deviation (face-size units) of the isotropic covariance of an unrefined map:
a prior guess of the detector's error, not a measurement (refine to measure it)."""

# Point groups of the face mesh (MediaPipe's FACEMESH_* connection sets, Apache-2.0):
# for reports, and for a fitter that treats the silhouette differently. "right"/"left"
# are the subject's sides.
DENSE_GROUPS: dict[str, tuple[int, ...]] = {
    "face_oval": (10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379,
                  378, 400, 377, 152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127,
                  162, 21, 54, 103, 67, 109),
    "lips": (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 185, 40, 39, 37, 0, 267,
             269, 270, 409, 78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 191, 80, 81,
             82, 13, 312, 311, 310, 415),
    "right_eye": (33, 7, 163, 144, 145, 153, 154, 155, 133, 173, 157, 158, 159, 160, 161,
                  246),
    "left_eye": (263, 249, 390, 373, 374, 380, 381, 382, 362, 398, 384, 385, 386, 387, 388,
                 466),
    "right_eyebrow": (46, 53, 52, 65, 55, 70, 63, 105, 66, 107),
    "left_eyebrow": (276, 283, 282, 295, 285, 300, 293, 334, 296, 336),
    "nose_midline": (168, 6, 197, 195, 5, 4, 1, 19, 94, 2),
}

_FORMAT = "headrecon-dense-map"
#: The detections of refined maps that predate :attr:`DenseMap.detector`: MediaPipe's
#: single pass of the plain mesh.
LEGACY_DETECTOR = SINGLE_PASS_KEY


def dense_name(i: int) -> str:
    """Landmark name of face-mesh point ``i``: ``dense_name(7) == 'mp007'``."""
    i = int(i)
    if not 0 <= i < DENSE_POINTS:
        raise InvalidInputError(f"face-mesh index: expected 0..{DENSE_POINTS - 1}, got {i}")
    return f"mp{i:03d}"


def dense_face_size(points_2d: np.ndarray) -> float:
    """Face size of a set of 2D points: √(area of their bounding box), px.

    Args:
        points_2d: (P, 2) pixels; rows with NaN are ignored (at least 2 finite rows).
    """
    p = np.asarray(points_2d, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ShapeMismatchError(f"points_2d: expected shape (P, 2), got {p.shape}")
    p = p[np.isfinite(p).all(1)]
    if len(p) < 2:
        raise InvalidInputError(f"points_2d: expected at least 2 finite points, got {len(p)}")
    ext = p.max(0) - p.min(0)
    return float(np.sqrt(max(ext[0] * ext[1], 1e-12)))


# ----------------------------------------------------------------------------- the map
@dataclass(frozen=True, eq=False)
class DenseMap:
    """Where the detector's face-mesh points lie on one model, and how noisy they are.

    Attributes:
        point_ids: (L,) int64 face-mesh indices kept, sorted, L <= 468.
        triangles: (L, 3) int64 model vertex ids.
        weights: (L, 3) float64 barycentric weights, rows sum to 1.
        covariance: (L, 2, 2) float64, the detector's 2D error covariance of each point in
            units of ``face_size²`` (:func:`dense_face_size`); isotropic
            ``DEFAULT_SIGMA²`` for an unrefined map.
        model_digest: :meth:`headrecon.Model.digest` of the model it belongs to.
        n_dropped: face-mesh points not in the map (outside the model's face coverage,
            or too rarely detected to refine); ``L + n_dropped == 468``.
        source: how it was made (``"nicp"``, ``"refined on 40 renders"``).
        format_version: file format version.
        mean_digest: :func:`mean_digest` of the model (its mean shape, topology, regions
            and landmarks, not its basis): lets :func:`dense_map_for` reuse the map for a
            model that differs only in its modes (e.g. truncated to fewer components).
        modes: (L, 2, k) float64 or None, the detector's correlated error modes in
            face-size units (:func:`error_modes`): over renders, the detections of all
            points move together as ``modes @ c`` with ``c ~ N(0, I)``, plus independent
            per-point noise of covariance ``mode_covariance``.
        mode_covariance: (L, 2, 2) float64 or None (with ``modes``), face-size² units.
        detector: :attr:`headrecon.landmarks2d.LandmarkerConfig.points_key` of the
            detections a refined map was refined on (maps written before the key was
            recorded read as :data:`LEGACY_DETECTOR`); ``""`` for an unrefined map.
        probe: :func:`mean_probe` of the model (``None`` in older files): checked by
            :meth:`check_model` within a tolerance (the map is found by the model's
            declared source id, never by a digest).
        artifact: the store's record of the file it was read from (``Artifact.to_dict()``:
            kind, key, path...; not saved), for results to list.
    """

    point_ids: np.ndarray
    triangles: np.ndarray
    weights: np.ndarray
    covariance: np.ndarray
    model_digest: str
    n_dropped: int
    source: str
    format_version: int = 1
    mean_digest: str = ""
    modes: np.ndarray | None = None
    mode_covariance: np.ndarray | None = None
    detector: str = ""
    probe: ShapeProbe | None = None
    artifact: dict | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        ids = as_array(self.point_ids, "point_ids", shape=(None,), dtype=np.int64)
        n = len(ids)
        if n and (ids.min() < 0 or ids.max() >= DENSE_POINTS or (np.diff(ids) <= 0).any()):
            raise InvalidInputError(
                f"point_ids: expected sorted unique indices in [0, {DENSE_POINTS}), got "
                f"range [{ids.min()}, {ids.max()}]")
        tri = as_array(self.triangles, "triangles", shape=(n, 3), dtype=np.int64)
        if n and tri.min() < 0:
            raise InvalidInputError("triangles: expected vertex ids >= 0")
        w = as_array(self.weights, "weights", shape=(n, 3))
        if n and not np.allclose(w.sum(1), 1.0, atol=1e-6):
            raise InvalidInputError("weights: expected barycentric rows summing to 1")
        cov = as_array(self.covariance, "covariance", shape=(n, 2, 2))
        if n and (not np.allclose(cov, cov.transpose(0, 2, 1), atol=1e-12)
                  or (np.linalg.eigvalsh(cov)[:, 0] <= 0).any()):
            raise InvalidInputError("covariance: expected symmetric positive definite 2x2 "
                                    "matrices")
        if int(self.n_dropped) != DENSE_POINTS - n:
            raise InvalidInputError(f"n_dropped: expected {DENSE_POINTS} - {n} = "
                                    f"{DENSE_POINTS - n}, got {self.n_dropped}")
        if int(self.format_version) != 1:
            raise InvalidInputError(f"format_version: expected 1, got {self.format_version}")
        if (self.modes is None) != (self.mode_covariance is None):
            raise InvalidInputError("modes, mode_covariance: expected both or neither")
        if self.modes is not None:
            modes = as_array(self.modes, "modes", shape=(n, 2, None)).copy()
            mcov = as_array(self.mode_covariance, "mode_covariance", shape=(n, 2, 2)).copy()
            if n and (not np.allclose(mcov, mcov.transpose(0, 2, 1), atol=1e-12)
                      or (np.linalg.eigvalsh(mcov)[:, 0] <= 0).any()):
                raise InvalidInputError("mode_covariance: expected symmetric positive "
                                        "definite 2x2 matrices")
            for a in (modes, mcov):
                a.setflags(write=False)
            object.__setattr__(self, "modes", modes)
            object.__setattr__(self, "mode_covariance", mcov)
        ids, tri, w, cov = (a.copy() for a in (ids, tri, w, cov))  # never freeze the caller's
        for a in (ids, tri, w, cov):
            a.setflags(write=False)
        object.__setattr__(self, "point_ids", ids)
        object.__setattr__(self, "triangles", tri)
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "model_digest", str(self.model_digest))
        object.__setattr__(self, "n_dropped", int(self.n_dropped))
        object.__setattr__(self, "source", str(self.source))
        object.__setattr__(self, "mean_digest", str(self.mean_digest))
        object.__setattr__(self, "detector", str(self.detector))

    def __len__(self) -> int:
        return len(self.point_ids)

    @property
    def refined(self) -> bool:
        """Whether the covariances were measured (:func:`refine_dense_map`)."""
        return self.source.startswith("refined")

    def landmarks(self) -> LandmarkSet:
        """The map as landmarks named ``dense_name(point_ids)`` (``mp000`` ...)."""
        return LandmarkSet(tuple(dense_name(i) for i in self.point_ids), self.triangles,
                           self.weights)

    def positions(self, vertices: object) -> np.ndarray:
        """(..., L, 3) the mapped points on ``vertices`` (..., V, 3)."""
        return self.landmarks().positions(vertices)

    def check_model(self, model: Model) -> None:
        """Raise :class:`InvalidInputError` unless the map fits ``model``: its shape probe
        (:func:`mean_probe`: the mean, topology, regions and iBUG-68 landmarks, within
        1e-3 mm) matches, or, for a map without one, its vertex ids are the model's."""
        if self.probe is not None and not self.probe.matches(mean_probe(model)):
            raise InvalidInputError(
                f"dense map: built for a model of another mean shape or topology than "
                f"{model.info.name!r} (its shape probe differs; made for digest "
                f"{self.model_digest})")
        if len(self) and self.triangles.max() >= model.n_vertices:
            raise InvalidInputError(f"dense map: vertex ids beyond the model's "
                                    f"{model.n_vertices} vertices")

    # ------------------------------------------------------------------ files
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``.npz`` (arrays + JSON metadata, no pickles) atomically."""
        from ..atomic import atomic_path

        meta = {"format": _FORMAT, "format_version": self.format_version,
                "model_digest": self.model_digest, "n_dropped": self.n_dropped,
                "source": self.source, "points": DENSE_POINTS,
                "mean_digest": self.mean_digest, "detector": self.detector}
        arrays = {"point_ids": self.point_ids, "triangles": self.triangles,
                  "weights": self.weights, "covariance": self.covariance,
                  "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)}
        if self.modes is not None:
            arrays |= {"modes": self.modes, "mode_covariance": self.mode_covariance}
        if self.probe is not None:
            arrays |= self.probe.to_arrays()
        with atomic_path(path, suffix=".npz") as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DenseMap:
        """Read a map written by :meth:`save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
            meta = json.loads(bytes(a.pop("meta")).decode())
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError) as e:
            raise FileFormatError(path, f"expected a headrecon dense map (.npz): {e}") from None
        if meta.get("format") != _FORMAT or meta.get("format_version") != 1:
            raise FileFormatError(path, f"expected format {_FORMAT} version 1, got "
                                        f"{meta.get('format')!r} {meta.get('format_version')!r}")
        try:
            refined = str(meta["source"]).startswith("refined")
            return cls(a["point_ids"], a["triangles"], a["weights"], a["covariance"],
                       meta["model_digest"], meta["n_dropped"], meta["source"],
                       meta["format_version"], meta.get("mean_digest", ""),
                       a.get("modes"), a.get("mode_covariance"),
                       meta.get("detector", LEGACY_DETECTOR if refined else ""),
                       ShapeProbe.from_arrays(a))
        except KeyError as e:
            raise FileFormatError(path, f"missing {e}") from None


def mean_digest(model: Model) -> str:
    """16 hex digits of SHA-1 over what a dense map's geometry depends on: the mean shape
    and triangles (float64 / int64), the regions and the iBUG-68 landmarks (the NICP's
    alignment and the calibration renders' painting) — not the modes, so a model truncated
    to fewer components shares it, nor other landmarks, so a model given ear landmarks
    (``headrecon models import`` adds them) does too."""
    import hashlib

    h = hashlib.sha1(b"dense-map-mean/2")
    h.update(np.ascontiguousarray(model.shape.mean, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(model.faces, dtype=np.int64).tobytes())
    lm = model.landmarks
    hash_regions_and_landmarks(h, model, lm.subset([n for n in IBUG68 if n in lm]))
    return h.hexdigest()[:16]


def mean_probe(model: Model) -> ShapeProbe:
    """:func:`mean_digest`'s content read with a tolerance: the
    :class:`~headrecon.model.ShapeProbe` of the mean and its iBUG-68 landmarks (no modes)."""
    lm = model.landmarks
    return ShapeProbe.of(model, modes=False, landmarks=lm.subset([n for n in IBUG68 if n in lm]))


def coverage_faces(model: Model, region: str | None) -> np.ndarray:
    """(F', 3) the model's triangles with at least one vertex in ``region`` (all
    triangles when ``region`` is None or the model has no such region)."""
    faces = model.faces
    if region is None or region not in model.regions:
        return faces
    mask = model.region_mask(region)
    return faces[mask[faces].any(1)]


def _mesh_ibug_landmarks(names: tuple[str, ...]) -> LandmarkSet:
    """The canonical mesh's iBUG points (means of 1-2 mesh vertices) as a LandmarkSet."""
    table = dict(zip(IBUG68, mesh_to_ibug68_indices(), strict=True))
    tri = np.zeros((len(names), 3), np.int64)
    w = np.zeros((len(names), 3))
    for row, n in enumerate(names):
        ids = table[n]
        if len(ids) > 3:  # pragma: no cover - the committed table has 1 or 2 per point
            raise InvalidInputError(f"{n}: expected at most 3 mesh points, got {len(ids)}")
        tri[row, :] = ids[0]
        tri[row, : len(ids)] = ids
        w[row, : len(ids)] = 1.0 / len(ids)
    return LandmarkSet(names, tri, w)


def _eye_distance(model: Model) -> float:
    lm = model.landmarks
    if all(n in lm for n in ("ibug37", "ibug46")):
        p = lm.subset(["ibug37", "ibug46"]).positions(model.shape.mean)
        return float(np.linalg.norm(p[0] - p[1]))
    raise InvalidInputError(f"model {model.info.name!r}: expected landmarks ibug37 and "
                            f"ibug46 (the outer eye corners)")


def _default_nicp() -> NICPConfig:
    # The similarity alignment is done before NICP (on the same landmarks), so NICP's own
    # is off. The landmark weight ends at 1 (not NICPConfig's 2): the MediaPipe -> iBUG
    # table is approximate (a point may be the mean of two mesh vertices), so it guides
    # the registration without pinning it.
    return NICPConfig(landmark_weights=(10.0, 5.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0),
                      initial_alignment="none")


@dataclass(frozen=True, kw_only=True)
class DenseMapConfig:
    """Settings of :func:`initial_dense_map`.

    Attributes:
        coverage_region: the model region that is its face; the registration target and
            the coverage are the triangles touching it (all triangles when the model has
            no such region, e.g. the Surrey Face Model, whose coverage ends at its border).
        landmarks: iBUG points used for the similarity alignment and as NICP landmarks
            (those the model lacks are skipped; at least 6 needed). Default: the inner
            points iBUG 18-68 — the jaw line (1-17) is a silhouette the face mesh places
            differently.
        max_distance: drop a point whose registered position is farther than this from the
            model surface, as a fraction of the model mean's outer-eye-corner distance
            (iBUG 37-46; 0.1 is about 9 mm on an adult face).
        border_tolerance: drop a point whose closest surface point lies on the coverage's
            border and is farther than this (same units; 0.01 is about 1 mm): it lies
            beyond the border. A point *on* the border (e.g. a template that is the
            canonical mesh itself) is kept.
        nicp: the NICP settings.
        default_sigma: the isotropic standard deviation of the unrefined map's
            covariance, face-size units.
    """

    coverage_region: str | None = "face"
    landmarks: tuple[str, ...] = IBUG68[17:]
    max_distance: float = 0.1
    border_tolerance: float = 0.01
    nicp: NICPConfig = field(default_factory=_default_nicp)
    default_sigma: float = DEFAULT_SIGMA

    def __post_init__(self) -> None:
        bad = [n for n in self.landmarks if n not in IBUG68]
        if bad:
            raise InvalidInputError(f"landmarks: expected iBUG names ibug01..ibug68, got {bad}")
        if not self.max_distance > 0:
            raise InvalidInputError(f"max_distance: expected > 0, got {self.max_distance}")
        if not self.border_tolerance >= 0:
            raise InvalidInputError(f"border_tolerance: expected >= 0, got "
                                    f"{self.border_tolerance}")
        if not self.default_sigma > 0:
            raise InvalidInputError(f"default_sigma: expected > 0, got {self.default_sigma}")


def _check_canonical(canonical: Mesh) -> None:
    if not isinstance(canonical, Mesh):
        raise InvalidInputError(f"canonical: expected a headrecon Mesh, got "
                                f"{type(canonical).__name__}")
    if canonical.n_vertices != DENSE_POINTS:
        raise ShapeMismatchError(f"canonical: expected the {DENSE_POINTS}-vertex face mesh, "
                                 f"got {canonical.n_vertices} vertices")


def _check_model(model: Model) -> None:
    if not isinstance(model, Model):
        raise InvalidInputError(f"model: expected a headrecon Model, got {type(model).__name__}")
    as_array(model.shape.mean, "model mean", shape=(None, 3))  # finite


def _on_border(cp, faces: np.ndarray, n_vertices: int) -> np.ndarray:
    return OpenBoundary.of(faces, n_vertices).contains(cp)


def initial_dense_map(model: Model, canonical: Mesh, *,
                      config: DenseMapConfig | None = None) -> DenseMap:
    """The face-mesh points on ``model`` by NICP of the canonical mesh onto its mean.

    Args:
        model: any model whose landmarks include iBUG points (``ibugNN``), mm.
        canonical: the canonical face mesh, 468 vertices in face-mesh order, any units
            and pose (:func:`canonical_face_mesh`; the similarity alignment removes both).
        config: :class:`DenseMapConfig`.

    Returns:
        An unrefined :class:`DenseMap` (``source == "nicp"``, isotropic covariances).
    """
    cfg = config or DenseMapConfig()
    _check_model(model)
    _check_canonical(canonical)
    names = tuple(n for n in cfg.landmarks if n in model.landmarks)
    if len(names) < 6:
        raise InvalidInputError(f"model {model.info.name!r}: expected at least 6 of the iBUG "
                                f"landmarks {cfg.landmarks[0]}..{cfg.landmarks[-1]}, got "
                                f"{len(names)}")
    mean = model.shape.mean
    faces = coverage_faces(model, cfg.coverage_region)
    target_lm = model.landmarks.subset(names).positions(mean)
    source_lm = _mesh_ibug_landmarks(names)
    align = procrustes(source_lm.positions(canonical.vertices), target_lm)
    src = align.apply(canonical.vertices)
    lm_rms = float(np.sqrt(((source_lm.positions(src) - target_lm) ** 2).sum(1).mean()))
    res = nricp(src, canonical.faces, mean, faces, source_landmarks=source_lm,
                target_landmarks=target_lm, config=cfg.nicp)
    index = SurfaceIndex(mean, faces)
    cp = index.query(np.asarray(res.vertices))
    eye = _eye_distance(model)
    limit = cfg.max_distance * eye
    far = cp.distances > limit
    border = _on_border(cp, faces, model.n_vertices) & (cp.distances > cfg.border_tolerance * eye)
    keep = ~(far | border)
    ids = np.flatnonzero(keep)
    log.info("dense map for %r: similarity rms %.2f mm on %d iBUG points, NICP %d iterations "
             "(%.1f s, residual %.2f mm); kept %d of %d (%d beyond %.1f mm, %d on the "
             "coverage border)", model.info.name, lm_rms, len(names), res.n_iterations,
             res.seconds, res.residual, len(ids), DENSE_POINTS, int(far.sum()), limit,
             int((border & ~far).sum()))
    cov = np.tile(np.eye(2) * cfg.default_sigma**2, (len(ids), 1, 1))
    return DenseMap(ids, faces[cp.face_ids[keep]], cp.barycentric[keep], cov,
                    model.digest(), DENSE_POINTS - len(ids), "nicp",
                    mean_digest=mean_digest(model), probe=mean_probe(model))


# ----------------------------------------------------------------------------- observations
@dataclass(frozen=True, eq=False)
class DenseObservations:
    """Detections on N renders of heads with known geometry and camera.

    Attributes:
        vertices: (N, V, 3) float64 the rendered heads' vertices, mm, model frame (the
            model's topology).
        K: (N, 3, 3) intrinsics, px.
        R: (N, 3, 3) cam_from_world rotations (OpenCV convention).
        t: (N, 3) cam_from_world translations, mm.
        points: (N, 468, 2) the detector's face-mesh points, px (OpenCV pixel centres);
            NaN rows where a point, or a whole render, has no detection.
        detector: :attr:`headrecon.landmarks2d.LandmarkerConfig.points_key` of the
            detections (kept by :func:`refine_dense_map` as :attr:`DenseMap.detector`).
    """

    vertices: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    detector: str = ""

    def __post_init__(self) -> None:
        v = as_array(self.vertices, "vertices", shape=(None, None, 3))
        n = len(v)
        if n == 0:
            raise InvalidInputError("observations: expected at least one render, got 0")
        k = as_array(self.K, "K", shape=(n, 3, 3))
        r = as_array(self.R, "R", shape=(n, 3, 3))
        t = as_array(self.t, "t", shape=(n, 3))
        p = as_array(self.points, "points", shape=(n, DENSE_POINTS, 2), finite=False)
        if np.isinf(p).any():
            raise InvalidInputError("points: expected finite values or NaN, got inf")
        for name, a in (("vertices", v), ("K", k), ("R", r), ("t", t), ("points", p)):
            object.__setattr__(self, name, a)

    @property
    def n_renders(self) -> int:
        return len(self.vertices)

    def subset(self, index: object) -> DenseObservations:
        """The renders selected by ``index`` (a slice, ids or a bool mask)."""
        return DenseObservations(self.vertices[index], self.K[index], self.R[index],
                                 self.t[index], self.points[index], self.detector)

    def face_sizes(self) -> np.ndarray:
        """(N,) :func:`dense_face_size` of each render's detections (NaN with < 2 points)."""
        out = np.full(self.n_renders, np.nan)
        for i, p in enumerate(self.points):
            if np.isfinite(p).all(1).sum() >= 2:
                out[i] = dense_face_size(p)
        return out


def _project(x: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray):
    from ..camera import project_points

    proj = project_points(x, K, R, t)
    return np.asarray(proj.pixels), np.asarray(proj.depth)


def _back_project(vertices: np.ndarray, faces: np.ndarray, K, R, t, q: np.ndarray,
                  miss_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays through pixels ``q`` (P, 2) first meet the surface.

    Returns (P,) row ids into ``faces`` (-1: none) and (P, 3) perspective-correct
    barycentric weights. A pixel whose ray misses every triangle takes the surface vertex
    nearest to it in the image, if within ``miss_px`` (the silhouette and the holes'
    rims: the detector places points there that the ray grazes).
    """
    from scipy.spatial import cKDTree

    pix, z = _project(vertices, K, R, t)
    out_f = np.full(len(q), -1, np.int64)
    out_w = np.zeros((len(q), 3))
    ok_q = np.flatnonzero(np.isfinite(q).all(1))
    front = (z[faces] > 0).all(1)
    fids = np.flatnonzero(front)
    if not len(ok_q) or not len(fids):
        return out_f, out_w
    tri = pix[faces[fids]]  # (F, 3, 2)
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(1)
    tree = cKDTree(cen)
    lists = tree.query_ball_point(q[ok_q], float(rad.max()) * (1 + 1e-9))
    qi = np.repeat(ok_q, [len(x) for x in lists])
    fi = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=len(qi))
    keep = np.linalg.norm(q[qi] - cen[fi], axis=1) <= rad[fi] * (1 + 1e-9)
    qi, fi = qi[keep], fi[keep]
    a, b, c = tri[fi, 0], tri[fi, 1], tri[fi, 2]
    p = q[qi]
    den = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    good = np.abs(den) > 1e-12
    den = np.where(good, den, 1.0)
    ab, ac, ap = b - a, c - a, p - a
    l1 = (ap[:, 0] * ac[:, 1] - ac[:, 0] * ap[:, 1]) / den
    l2 = (ab[:, 0] * ap[:, 1] - ap[:, 0] * ab[:, 1]) / den
    lam = np.stack([1 - l1 - l2, l1, l2], 1)
    inside = good & (lam >= -1e-9).all(1)
    qi, fi, lam = qi[inside], fi[inside], np.clip(lam[inside], 0.0, None)
    # perspective-correct: 3D weights are proportional to lambda_k / z_k; depth 1/sum
    inv = lam / z[faces[fids[fi]]]
    s = inv.sum(1)
    depth = 1.0 / s
    w = inv / s[:, None]
    if len(qi):
        order = np.lexsort((depth, qi))
        first = np.ones(len(order), bool)
        first[1:] = qi[order][1:] != qi[order][:-1]
        pick = order[first]
        out_f[qi[pick]] = fids[fi[pick]]
        out_w[qi[pick]] = w[pick]
    miss = ok_q[out_f[ok_q] < 0]
    if len(miss) and miss_px > 0:
        used = np.unique(faces[fids])
        d, j = cKDTree(pix[used]).query(q[miss])
        near = d <= miss_px
        v = used[j[near]]
        # a triangle holding each vertex, with the vertex's weight 1
        owner = np.full(len(vertices), -1, np.int64)
        corner = np.zeros(len(vertices), np.int64)
        for k in range(3):
            owner[faces[fids, k]] = fids
            corner[faces[fids, k]] = k
        out_f[miss[near]] = owner[v]
        out_w[miss[near], corner[v]] = 1.0
    return out_f, out_w


def _visible(vertices: np.ndarray, faces: np.ndarray, K, R, t, points: np.ndarray,
             tolerance: float) -> np.ndarray:
    """(P,) whether surface points (P, 3) are at most ``tolerance`` mm behind the
    front-most surface under their own pixel."""
    pix, z = _project(points, K, R, t)
    f, w = _back_project(vertices, faces, K, R, t, pix, 0.0)
    _, zv = _project(vertices, K, R, t)
    ok = f >= 0
    front = np.full(len(points), -np.inf)
    front[ok] = np.einsum("pk,pk->p", w[ok], zv[faces[f[ok]]])
    return ok & (z > 0) & (z <= front + tolerance)


def _chi2_consistency(c: float) -> float:
    """E[d² ; d² <= c] / (2 P(d² <= c)) for d² ~ χ²₂: the factor by which a 2D Gaussian's
    covariance shrinks when trimmed at Mahalanobis² c (= F_χ²₄(c) / F_χ²₂(c))."""
    e = math.exp(-c / 2)
    return (1 - e * (1 + c / 2)) / (1 - e)


def robust_covariance(r: np.ndarray, *, chi2: float = 9.21, iterations: int = 20,
                      floor: float = 1e-10) -> np.ndarray:
    """Robust second moment (about zero) of 2D residuals ``r`` (M, 2).

    Starts from per-axis MADs about zero, then alternates trimming at Mahalanobis²
    ``chi2`` (default the 99 % quantile of χ²₂) and the inliers' second moment divided by
    :func:`_chi2_consistency` (unbiased for Gaussian residuals).
    """
    r = np.asarray(r, np.float64)
    s = 1.4826 * np.median(np.abs(r), 0)
    cov = np.diag(np.maximum(s, 1e-6) ** 2)
    k = _chi2_consistency(chi2)
    for _ in range(iterations):
        d2 = np.einsum("mi,ij,mj->m", r, np.linalg.inv(cov), r)
        inl = r[d2 <= chi2]
        if len(inl) < 3:
            break
        new = inl.T @ inl / len(inl) / k + np.eye(2) * floor
        if np.allclose(new, cov, rtol=1e-6, atol=0):
            cov = new
            break
        cov = new
    return 0.5 * (cov + cov.T)


@dataclass(frozen=True, kw_only=True)
class RefineConfig:
    """Settings of :func:`refine_dense_map`.

    Attributes:
        coverage_region: as :attr:`DenseMapConfig.coverage_region` (the surface hits and
            the refined points lie on).
        min_observations: a point back-projected in fewer renders keeps its previous
            place and covariance.
        inlier_distance: after the geometric median, only the back-projections within
            this distance of it are averaged (fraction of the outer-eye-corner distance;
            0.05 is about 4.5 mm): a point hidden in a render hits the occluder.
        miss_radius: a detection whose ray misses the surface takes the nearest projected
            vertex within this many face sizes (silhouette points), else counts as unseen.
        chi2: trimming threshold of the covariance (Mahalanobis², 9.21 = 99 % of χ²₂).
        visibility_tolerance: a mapped point counts as visible in a render when it is at
            most this far behind the front-most surface under its pixel (fraction of the
            eye-corner distance; 0.02 is about 2 mm).
        iterations: average -> snap rounds; from the second on, only renders where the
            current estimate is visible count.
        search_radius: then, among the surface points within this distance of the
            estimate (fraction of the eye-corner distance; 0.08 is about 7 mm; 0 turns
            the search off) or of the point's place before refinement, the one with the
            smallest robust reprojection error over the renders where the estimate is
            visible is taken: back-projections at grazing
            views scatter asymmetrically along the surface, the reprojection error does
            not. Candidates: every triangle whose centroid is within the radius, sampled
            on a 2-step barycentric grid, then around the best, the triangles within a
            quarter of the radius on a grid of ``search_subdivisions`` steps per edge.
            (On the synthetic head the radius 0.03 left the nose midline's held-out error
            above the initial map's; 0.08 brought it below; 0.12 changed little.)
        huber: the Huber threshold of that reprojection error, face-size units.
    """

    coverage_region: str | None = "face"
    min_observations: int = 5
    inlier_distance: float = 0.05
    miss_radius: float = 0.02
    chi2: float = 9.21
    visibility_tolerance: float = 0.02
    iterations: int = 3
    search_radius: float = 0.08
    search_subdivisions: int = 6
    huber: float = 0.01

    def __post_init__(self) -> None:
        if self.min_observations < 3:
            raise InvalidInputError(f"min_observations: expected >= 3, got "
                                    f"{self.min_observations}")
        for n in ("inlier_distance", "chi2"):
            if not getattr(self, n) > 0:
                raise InvalidInputError(f"{n}: expected > 0, got {getattr(self, n)}")
        if not self.miss_radius >= 0:
            raise InvalidInputError(f"miss_radius: expected >= 0, got {self.miss_radius}")
        if not self.visibility_tolerance >= 0:
            raise InvalidInputError(f"visibility_tolerance: expected >= 0, got "
                                    f"{self.visibility_tolerance}")
        if self.iterations < 1:
            raise InvalidInputError(f"iterations: expected >= 1, got {self.iterations}")
        if not self.search_radius >= 0:
            raise InvalidInputError(f"search_radius: expected >= 0, got {self.search_radius}")
        if self.search_subdivisions < 1:
            raise InvalidInputError(f"search_subdivisions: expected >= 1, got "
                                    f"{self.search_subdivisions}")
        if not self.huber > 0:
            raise InvalidInputError(f"huber: expected > 0, got {self.huber}")


def _bary_grid(m: int) -> np.ndarray:
    """(G, 3) barycentric points of a triangle's grid with ``m`` steps per edge."""
    g = [(i / m, j / m, (m - i - j) / m) for i in range(m + 1) for j in range(m + 1 - i)]
    return np.array(g)


def _search(mean, faces, obs, ids, tri, bary, seen, sizes, cfg, eye, before) -> None:
    """Per point, the candidate surface point near the estimate or near its place
    ``before`` (L, 3) refinement with the smallest Huber reprojection cost over its
    visible renders; updates ``tri`` / ``bary`` in place. Coarse to fine: every triangle
    within ``search_radius`` on a 2-step grid, then those within a quarter of it around
    the best on a ``search_subdivisions``-step grid."""
    from scipy.spatial import cKDTree

    coarse, fine = _bary_grid(2), _bary_grid(cfg.search_subdivisions)
    tree = cKDTree(mean[faces].mean(1))
    est = np.einsum("lk,lkd->ld", bary, mean[tri])
    r = cfg.search_radius * eye
    near = tree.query_ball_point(est, r)
    near0 = tree.query_ball_point(before, r)
    h = cfg.huber

    def best_of(j, rows, cand, grid):
        ct = np.concatenate([tri[j][None], np.repeat(faces[cand], len(grid), 0)])
        cb = np.concatenate([bary[j][None], np.tile(grid, (len(cand), 1))])
        p3 = np.einsum("ck,rckd->rcd", cb, obs.vertices[rows][:, ct])  # (R, C, 3)
        pix, _ = _project(p3, obs.K[rows], obs.R[rows], obs.t[rows])
        d = np.linalg.norm(pix - obs.points[rows, ids[j]][:, None], axis=2)
        d = d / sizes[rows, None]
        cost = np.where(d <= h, 0.5 * d * d, h * (d - 0.5 * h)).sum(0)
        k = int(np.argmin(cost))
        return ct[k], cb[k]

    for j in range(len(ids)):
        rows = np.flatnonzero(seen[:, j])
        cand = sorted(set(near[j]) | set(near0[j]))
        if len(rows) < cfg.min_observations or not cand:
            continue
        tri[j], bary[j] = best_of(j, rows, cand, coarse)
        p = bary[j] @ mean[tri[j]]
        cand = tree.query_ball_point(p, r / 4)
        if cand:
            tri[j], bary[j] = best_of(j, rows, cand, fine)


def _check_observations(model: Model, obs: DenseObservations) -> None:
    if not isinstance(obs, DenseObservations):
        raise InvalidInputError(f"observations: expected DenseObservations, got "
                                f"{type(obs).__name__}")
    if obs.vertices.shape[1] != model.n_vertices:
        raise ShapeMismatchError(f"observations.vertices: expected {model.n_vertices} "
                                 f"vertices per render (the model's), got "
                                 f"{obs.vertices.shape[1]}")


def refine_dense_map(model: Model, dense_map: DenseMap, observations: DenseObservations, *,
                     config: RefineConfig | None = None) -> DenseMap:
    """Move each mapped point to where the detector puts it, and measure its noise.

    Args:
        model: the model ``dense_map`` belongs to (mm).
        dense_map: its current map (e.g. :func:`initial_dense_map`).
        observations: :class:`DenseObservations` of renders of ``model`` samples.
        config: :class:`RefineConfig`.

    Returns:
        A :class:`DenseMap` with ``source == "refined on N renders"``: per point the robust
        average of the back-projected detections on the mean surface, and the covariance
        of the reprojection residuals (face-size units, see :func:`robust_covariance`).
        Points back-projected fewer than ``min_observations`` times keep their previous
        place and covariance.
    """
    cfg = config or RefineConfig()
    _check_model(model)
    dense_map.check_model(model)
    _check_observations(model, observations)
    obs = observations
    mean = model.shape.mean
    faces = coverage_faces(model, cfg.coverage_region)
    ids = dense_map.point_ids
    sizes = obs.face_sizes()
    n, L = obs.n_renders, len(ids)
    eye = _eye_distance(model)
    index = SurfaceIndex(mean, faces)
    hits = np.full((n, L, 3), np.nan)
    for i in range(n):
        if not np.isfinite(sizes[i]):
            continue
        f, w = _back_project(obs.vertices[i], faces, obs.K[i], obs.R[i], obs.t[i],
                             obs.points[i, ids], cfg.miss_radius * sizes[i])
        ok = f >= 0
        hits[i, ok] = np.einsum("lk,lkd->ld", w[ok], mean[faces[f[ok]]])
    tri, bary = dense_map.triangles.copy(), dense_map.weights.copy()
    ever = np.zeros(L, bool)
    for it in range(cfg.iterations):
        # After the first round, only renders where the current estimate is visible count:
        # a hidden point's ray meets its occluder. (The first round takes every render: the
        # initial estimate may itself be hidden where the detector's point is not.)
        cur = DenseMap(ids, tri, bary, dense_map.covariance, dense_map.model_digest,
                       dense_map.n_dropped, dense_map.source)
        seen = np.isfinite(hits[..., 0])
        for i in range(n):
            if it and seen[i].any():
                seen[i] &= _visible(obs.vertices[i], faces, obs.K[i], obs.R[i], obs.t[i],
                                    cur.positions(obs.vertices[i]), cfg.visibility_tolerance
                                    * eye)
        refine = seen.sum(0) >= cfg.min_observations
        ever |= refine
        target = cur.positions(mean)
        for j in np.flatnonzero(refine):
            x = hits[seen[:, j], j]
            m = geometric_median(x)
            inl = x[np.linalg.norm(x - m, axis=1) <= cfg.inlier_distance * eye]
            target[j] = geometric_median(inl) if len(inl) >= 3 else m
        cp = index.query(target[refine])
        tri[refine] = faces[cp.face_ids]
        bary[refine] = cp.barycentric
    if cfg.search_radius > 0 and ever.any():
        _search(mean, faces, obs, ids, tri, bary, seen & ever, sizes, cfg, eye,
                dense_map.positions(mean))
    new = DenseMap(ids, tri, bary, dense_map.covariance, dense_map.model_digest,
                   dense_map.n_dropped, dense_map.source)
    res = dense_residuals(new, obs)
    r = res.normalized
    cov = dense_map.covariance.copy()
    # every render with a detection counts (hidden points too: the fitter sees the
    # detector's guess for them as well)
    measured = ever & (np.isfinite(r[..., 0]).sum(0) >= cfg.min_observations)
    for j in np.flatnonzero(measured):
        rj = r[np.isfinite(r[:, j, 0]), j]
        cov[j] = robust_covariance(rj, chi2=cfg.chi2)
    moved = np.linalg.norm(new.positions(mean) - dense_map.positions(mean), axis=1)
    log.info("dense map refined on %d renders: %d of %d points moved (median %.2f mm), "
             "%d kept their place (visible in < %d renders)", n, int(ever.sum()), L,
             float(np.median(moved[ever])) if ever.any() else 0.0,
             int((~ever).sum()), cfg.min_observations)
    return DenseMap(ids, tri, bary, cov, dense_map.model_digest, dense_map.n_dropped,
                    f"refined on {n} renders", mean_digest=mean_digest(model),
                    detector=obs.detector, probe=mean_probe(model))


class DenseResiduals(NamedTuple):
    """Detector minus mapped point, per render and point.

    Attributes:
        pixels: (N, L, 2) px (NaN where there is no detection).
        face_size: (N,) :func:`dense_face_size` of each render's detections, px.
    """

    pixels: np.ndarray
    face_size: np.ndarray

    @property
    def normalized(self) -> np.ndarray:
        """(N, L, 2) residuals in face-size units."""
        return self.pixels / self.face_size[:, None, None]

    def summary(self, columns: object | None = None) -> dict:
        """Median and 90th percentile of the 2D error norm over every finite (render,
        point) pair (``columns``: optional (L,) bool mask or ids of the points to pool),
        in face-size units and px, and the number of pairs."""
        px = np.linalg.norm(self.pixels, axis=2)
        fs = px / self.face_size[:, None]
        if columns is not None:
            px, fs = px[:, columns], fs[:, columns]
        ok = np.isfinite(fs)
        if not ok.any():
            return {"n": 0}
        return {"n": int(ok.sum()),
                "median_face": float(np.median(fs[ok])),
                "p90_face": float(np.percentile(fs[ok], 90)),
                "median_px": float(np.median(px[ok])),
                "p90_px": float(np.percentile(px[ok], 90))}


def dense_residuals(dense_map: DenseMap, observations: DenseObservations) -> DenseResiduals:
    """The 2D error of the detector against ``dense_map`` on known renders: each mapped
    point projected with the render's camera, subtracted from the detection."""
    obs = observations
    if len(dense_map) and dense_map.triangles.max() >= obs.vertices.shape[1]:
        raise ShapeMismatchError(f"observations.vertices: expected at least "
                                 f"{dense_map.triangles.max() + 1} vertices, got "
                                 f"{obs.vertices.shape[1]}")
    p3 = dense_map.positions(obs.vertices)  # (N, L, 3)
    pix, _ = _project(p3, obs.K, obs.R, obs.t)
    return DenseResiduals(obs.points[:, dense_map.point_ids] - pix, obs.face_sizes())


def _error_vectors(dense_map: DenseMap, observations: DenseObservations) -> np.ndarray:
    """(N, 2L) the centred error vectors (face sizes) of the renders where every mapped
    point was detected."""
    r = dense_residuals(dense_map, observations).normalized  # (N, L, 2)
    e = r[np.isfinite(r).all((1, 2))].reshape(-1, 2 * r.shape[1])
    return e - e.mean(0) if len(e) else e


def error_variance_shares(dense_map: DenseMap, observations: DenseObservations,
                          ks: tuple[int, ...] = (1, 3, 5, 10, 20)) -> dict[int, float]:
    """Share of the detector's error variance (over renders with every point detected)
    that the first k principal directions carry, for each k in ``ks`` — how correlated
    the points' errors are (independent points: k / 2L)."""
    s2 = np.linalg.svd(_error_vectors(dense_map, observations), compute_uv=False) ** 2
    return {k: float(s2[:k].sum() / s2.sum()) for k in ks}


def error_modes(dense_map: DenseMap, observations: DenseObservations, n_modes: int = 10,
                *, chi2: float = 9.21) -> DenseMap:
    """``dense_map`` with the detector's correlated error modes measured on known renders.

    The per-point covariances of :func:`refine_dense_map` treat every point's error as
    independent, but on renders the detector's 468 points move together: on the
    synthetic face the first 3 principal directions of the per-render error vectors
    carry 69 % of their variance, 10 carry 90 % (ICT-FaceKit: 44 %, 76 %; docs/fitting.md)
    — the network's guesses of pose and face shape, off as a whole. Modelled as the
    factor model ``e = M c + ε`` (``e``: a render's (L, 2) residuals in face sizes,
    ``c ~ N(0, I_k)``, ``ε_l ~ N(0, D_l)`` independent per point; Tipping & Bishop 1999's
    probabilistic PCA with a per-point noise), so the fit can explain such a pattern by
    ``c`` instead of the shape (:mod:`headrecon.fitting.solver`). Exact on synthetic data,
    but on the benchmark renders it made the fits worse (the modes look like a change of
    pitch, docs/fitting.md), so maps carry none unless asked for
    (``headrecon models dense-map --error-modes K``).

    ``M``: the first ``n_modes`` principal directions of the centred residual vectors of
    the renders where the map's every point was detected, scaled by their standard
    deviations; ``D_l``: the robust covariance (:func:`robust_covariance`) of what is left
    of each point's residuals, times ``N / (N - k)`` for the ``k`` directions fitted to
    the same ``N`` renders.

    Raises:
        InvalidInputError: fewer than ``2 n_modes`` complete renders.
    """
    if n_modes < 1:
        raise InvalidInputError(f"n_modes: expected >= 1, got {n_modes}")
    e = _error_vectors(dense_map, observations)
    N, L = len(e), len(dense_map)
    if N < 2 * n_modes:
        raise InvalidInputError(f"observations: expected at least {2 * n_modes} renders "
                                f"with every point detected for {n_modes} modes, got {N}")
    _, s, vt = np.linalg.svd(e, full_matrices=False)
    k = n_modes
    modes = (vt[:k].T * (s[:k] / math.sqrt(N - 1))).reshape(L, 2, k)
    rest = (e - (e @ vt[:k].T) @ vt[:k]).reshape(N, L, 2)
    inflate = N / (N - k)
    cov = np.stack([robust_covariance(rest[:, j], chi2=chi2) for j in range(L)]) * inflate
    share = float((s[:k] ** 2).sum() / (s ** 2).sum())
    log.info("detector error modes: %d of %d directions carry %.0f %% of the variance of "
             "%d renders", k, 2 * L, 100 * share, N)
    return replace(dense_map, modes=modes, mode_covariance=cov)


# ----------------------------------------------------------------------------- store
#: Artifact kinds (:mod:`headrecon.artifacts`): a map refined on renders (settings: the
#: detections' points key) and the initial NICP map (settings: the DenseMapConfig).
REFINED_KIND = "dense-map"
INITIAL_KIND = "dense-map-initial"


def refined_settings(detector: str | None = None) -> dict:
    """The settings that key a refined map: the detections' points key (default: the
    default landmarker's)."""
    return {"detector": default_points_key() if detector is None else detector}


def _load_artifact(art, model: Model) -> DenseMap:
    """The map in artifact ``art``, checked against ``model`` (its shape probe).

    Raises:
        ArtifactError: the file is not a dense map, or one of a model of another mean
            shape or topology, naming the file and the model.
    """
    from ..artifacts import ArtifactError

    try:
        m = DenseMap.load(art.path)
        m.check_model(model)
    except (FileFormatError, InvalidInputError) as e:
        raise ArtifactError(f"dense map artifact {art.path} of {model.info.name!r} "
                            f"({art.source_id}): {e}") from None
    return replace(m, artifact=art.to_dict())


def find_refined_map(model: Model, *, cache_dir: str | os.PathLike[str] | None = None,
                     detector: str | None = None, store=None) -> DenseMap | None:
    """The refined dense map of ``model`` for the detections of ``detector`` (a
    :attr:`headrecon.landmarks2d.LandmarkerConfig.points_key`; default the default
    landmarker's), or None; looks only, builds and writes nothing.

    Artifact kind :data:`REFINED_KIND` keyed by the model's declared source id
    (:func:`headrecon.provenance.source_id_of`) and :func:`refined_settings`: in the cache's
    store (``<cache>/artifacts/dense-map/``, where ``headrecon models dense-map`` writes),
    then the shipped one (``headrecon/data/artifacts/dense-map/``: the synthetic default's
    and ICT-FaceKit's). The map's shape probe (:func:`mean_probe`) is checked on loading.

    Raises:
        ArtifactError: the stored map belongs to a model of another shape.
    """
    from ..artifacts import default_store
    from ..provenance import source_id_of

    _check_model(model)
    store = default_store(cache_dir) if store is None else store
    art = store.get(REFINED_KIND, source_id_of(model), refined_settings(detector))
    return None if art is None else _load_artifact(art, model)


def store_refined_map(dense_map: DenseMap, model: Model, *,
                      cache_dir: str | os.PathLike[str] | None = None, store=None):
    """Write a refined map of ``model`` to the artifact store (keyed by its detector);
    returns the :class:`~headrecon.artifacts.Artifact`."""
    from ..artifacts import default_store
    from ..provenance import source_id_of

    if not dense_map.refined:
        raise InvalidInputError(f"dense map: expected a refined map, got {dense_map.source!r}")
    dense_map.check_model(model)
    store = default_store(cache_dir) if store is None else store
    return store.put(REFINED_KIND, source_id_of(model), refined_settings(dense_map.detector),
                     lambda tmp: dense_map.save(tmp))


def dense_map_command(model: Model, detector: str | None = None) -> str:
    """The command that refines ``model``'s dense map on ``detector``'s detections."""
    cmd = f"headrecon models dense-map {model.info.name}"
    # a points key starts with its face mesh's name ("attention+second-pass+mirror")
    mesh = (detector or default_points_key()).split("+")[0]
    if mesh in LANDMARKER_MODELS and detector not in (None, default_points_key()):
        cmd += f" --landmarker {mesh}"
    return cmd


def _no_refined_map(model: Model, detector: str | None) -> Exception:
    cmd = dense_map_command(model, detector)
    return MissingArtifactError(
        f"model {model.info.name!r} ({model.info.source_id}): expected a dense map refined "
        f"on {detector or default_points_key()!r} detections, found none in the artifact "
        f"store; build it with `{cmd}` (once per model and face mesh: 43 s on two cores "
        f"for the synthetic default's 60 renders), or "
        f"fit with the unrefined NICP map explicitly (`--dense-map initial`; Python: "
        f"allow_initial_map=True), whose isotropic covariance fits less well "
        f"(docs/fitting.md)", kind=REFINED_KIND, command=cmd)


def dense_map_for(model: Model, *, cache_dir: str | os.PathLike[str] | None = None,
                  config: DenseMapConfig | None = None,
                  detector: str | None = None, store=None,
                  allow_initial_map: bool = False) -> DenseMap:
    """The dense map of ``model``: the refined one; the initial one only when asked for.

    A refined map for the detections of ``detector`` (:func:`find_refined_map`: its
    covariances and places are those of that detector; default: the default
    landmarker's). Without one, :class:`~headrecon.errors.MissingArtifactError` naming
    ``headrecon models dense-map MODEL``, unless ``allow_initial_map``: then
    :func:`initial_dense_map` from :func:`canonical_face_mesh` (artifact
    :data:`INITIAL_KIND`, keyed by the source id and ``config``; built once when
    processes ask together), with a WARNING that it is unrefined; the map's
    ``artifact`` kind says which it is (``fit.json`` and ``parameters.json`` list it)."""
    from ..artifacts import default_store
    from ..provenance import source_id_of

    store = default_store(cache_dir) if store is None else store
    m = find_refined_map(model, detector=detector, store=store)
    if m is not None:
        return m
    if not allow_initial_map:
        raise _no_refined_map(model, detector)
    cfg = config or DenseMapConfig()

    def build(tmp):
        initial_dense_map(model, canonical_face_mesh(), config=cfg).save(tmp)

    art = store.build_once(INITIAL_KIND, source_id_of(model), {"config": asdict(cfg)}, build)
    log.warning("dense map for %r is the unrefined NICP map, as asked (isotropic covariance "
                "%.3g face sizes; %s) — refine it with `%s`", model.info.name,
                cfg.default_sigma, art.path, dense_map_command(model, detector))
    return _load_artifact(art, model)


def dense_map_for_landmarker(model: Model, landmarker_config=None, *,
                             cache_dir: str | os.PathLike[str] | None = None,
                             allow_initial_map: bool = False) -> DenseMap:
    """The dense map to fit the detections of ``landmarker_config`` with
    (:class:`headrecon.landmarks2d.LandmarkerConfig`; default the default landmarker):
    a map refined on that landmarker's detections (``headrecon models dense-map MODEL
    --landmarker attention``) where there is one, else the default landmarker's refined
    map, with a warning that its places and covariances were measured on another face
    mesh; else, as :func:`dense_map_for`, an error naming the command that refines it,
    or the initial map with ``allow_initial_map``. Cheap when a map exists: callers run
    it before any work."""
    key = points_key_of(landmarker_config)
    if key != default_points_key():
        m = find_refined_map(model, cache_dir=cache_dir, detector=key)
        if m is not None:
            return m
        m = find_refined_map(model, cache_dir=cache_dir)
        if m is None and not allow_initial_map:
            raise _no_refined_map(model, key)
        if m is not None:
            log.warning("no dense map of %r refined on %r detections; using the default "
                        "face mesh's (refine one with `%s`)", model.info.name, key,
                        dense_map_command(model, key))
            return m
    return dense_map_for(model, cache_dir=cache_dir, allow_initial_map=allow_initial_map)
