"""Carry an annotated reference head's landmarks and regions onto another model's mean.

A model a user brings (LYHM, LSFM, BFM, FLAME releases) has no landmarks and no regions,
in a topology nobody here has seen. :func:`transfer_annotations` gives its mean surface
those of a reference (the synthetic default head, or any annotated head such as
ICT-FaceKit):

1. **Frame check** (:func:`check_frame`). Units from the extent (a head is 150–800 mm
   across its bounding-box diagonal: centimetres and metres are told apart), axes by a
   coarse alignment tried under the 24 axis-aligned rotations: when another rotation fits
   the reference clearly better than the model's own frame, the model is not +y up, +z
   forward and :class:`FrameError` says which axes to pass.
2. **Coarse similarity** (:func:`coarse_alignment`): trimmed point-to-point ICP of the
   target's vertices onto the reference's (Besl & McKay 1992; trimmed after Chetverikov
   et al. 2002, the closest 70 % kept), each step a weighted Umeyama fit (1991), scale
   kept within ±35 % of the start (the target is in mm). Started from the centroids and
   from the most forward points (a face cut's centroid is not the head's).
   With ``guide_landmarks`` (iBUG points found on renders of the target) the similarity of
   the reference's landmarks onto them replaces it: two different heads' surfaces leave
   the alignment ambiguous by about a centimetre. Then refined from the reference's
   ``face`` region onto the target (trimmed ICP).
3. **Model fit and NICP**: the reference *model*'s closest instance to the target
   (:func:`~headrecon.registration.quality.fit_model_to_scan`), then optimal-step NICP
   of it onto the target mean (Amberg et al. 2007, :func:`~headrecon.registration.nricp`),
   correspondences on the target's open boundary dropped, so a face cut leaves the
   reference's cranium to its neighbours.
4. **Landmarks**: each reference landmark on the registered reference is carried to its
   closest point on the target surface (a barycentric landmark); on a face cut, one that
   lands on its boundary more than 1.5 mm off is not carried (no jaw beyond the cut);
   one farther than ``max_landmark_mm`` is carried and named. **Regions**: each target
   vertex takes the regions of the nearest registered reference vertex (within
   ``max_region_mm``).

Units mm, frames: the target's (+y up, +z forward after the check), the reference's
the same convention.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .._validate import as_array, check_faces
from ..errors import InvalidInputError
from ..landmarks import LandmarkSet
from ..mesh import Mesh, boundary_vertices
from ..model import Model
from .correspondence import SurfaceIndex
from .nricp import NICPConfig, nricp
from .procrustes import SimilarityTransform, procrustes, trimmed_procrustes

__all__ = [
    "AnnotationTransfer",
    "CoarseAlignment",
    "FrameError",
    "FrameCheck",
    "TransferConfig",
    "AXIS_ROTATIONS",
    "axes_rotation",
    "check_frame",
    "coarse_alignment",
    "model_kind",
    "transfer_annotations",
]

log = logging.getLogger(__name__)

#: Extent (bounding-box diagonal) of a head or a face surface in mm, inclusive range.
HEAD_DIAGONAL_MM = (150.0, 800.0)
_AXES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0),
         "+z": (2, 1.0), "-z": (2, -1.0)}


class FrameError(InvalidInputError):
    """A model's mean is not in mm, +y up, +z forward (the message says what to pass)."""


def _axis(name: str) -> np.ndarray:
    key = name if name[:1] in "+-" else f"+{name}"
    if key not in _AXES:
        raise InvalidInputError(f"axis: expected one of x, y, z, +x, -x, ..., got {name!r}")
    i, sign = _AXES[key]
    v = np.zeros(3)
    v[i] = sign
    return v


def axes_rotation(up: str = "+y", forward: str = "+z") -> np.ndarray:
    """(3, 3) rotation taking a model whose ``up`` / ``forward`` are the given axes of its
    file to headrecon's frame (+y up, +z forward): ``new = R @ old``."""
    u, f = _axis(up), _axis(forward)
    if abs(u @ f) > 0.5:
        raise InvalidInputError(f"up/forward: expected two different axes, got {up!r} and "
                                f"{forward!r}")
    r = np.stack([np.cross(u, f), u, f])
    return r


def _axis_name(v: np.ndarray) -> str:
    i = int(np.abs(v).argmax())
    return ("+" if v[i] > 0 else "-") + "xyz"[i]


#: The 24 proper rotations that map the coordinate axes onto the coordinate axes, each
#: with the (up, forward) of the file it turns into headrecon's frame; the identity first.
AXIS_ROTATIONS: tuple[tuple[str, str, np.ndarray], ...] = tuple(
    (u, f, axes_rotation(u, f))
    for u in ("+y", "-y", "+x", "-x", "+z", "-z")
    for f in ("+z", "-z", "+x", "-x", "+y", "-y")
    if u[1] != f[1]
)


# --------------------------------------------------------------------------- config
@dataclass(frozen=True, kw_only=True)
class TransferConfig:
    """Settings of :func:`transfer_annotations` (keyword-only).

    Attributes:
        kind: ``"head"`` (landmarks of the face and the ears; regions face, face_inner,
            cranium, ears, neck), ``"face"`` (iBUG-68, face and face_inner) or ``"auto"``
            (:func:`model_kind`).
        check_axes: try the 24 axis rotations and raise :class:`FrameError` when another
            fits clearly better than the model's own frame.
        axes_margin: ... "clearly": the other's trimmed RMS below this share of the own
            frame's.
        coarse_points: target vertices used by the coarse alignment.
        coarse_iterations: its ICP iterations.
        face_refine: after the whole-surface alignment, fit the similarity again from
            the reference's ``face`` region onto the target.
        model_fit_iterations: iterations of the reference model's fit to the target
            before NICP (:func:`~headrecon.registration.quality.fit_model_to_scan`;
            0: NICP from the coarsely aligned mean).
        nicp: the NICP settings (no landmarks: ``initial_alignment`` is unused).
        max_landmark_mm: a landmark whose registered position is farther than this from
            the target surface is named in the report (still carried).
        max_region_mm: a target vertex farther than this from the registered reference
            takes no region.
    """

    kind: Literal["auto", "head", "face"] = "auto"
    check_axes: bool = True
    axes_margin: float = 0.75
    coarse_points: int = 1500
    coarse_iterations: int = 40
    nicp: NICPConfig = field(default_factory=lambda: NICPConfig(
        stiffness=(50.0, 20.0, 5.0, 2.0, 0.8, 0.5), landmark_weights=(0.0,) * 6,
        max_iterations=8, normal_threshold_deg=60.0, drop_boundary=True,
        initial_alignment="none"))
    face_refine: bool = True
    model_fit_iterations: int = 10
    max_landmark_mm: float = 6.0
    max_region_mm: float = 15.0

    def __post_init__(self) -> None:
        if self.kind not in ("auto", "head", "face"):
            raise InvalidInputError(f"kind: expected 'auto', 'head' or 'face', got {self.kind!r}")
        if not 0 < self.axes_margin <= 1:
            raise InvalidInputError(f"axes_margin: expected (0, 1], got {self.axes_margin}")
        if self.coarse_points < 10 or self.coarse_iterations < 1:
            raise InvalidInputError("coarse_points/coarse_iterations: expected >= 10 / >= 1, "
                                    f"got {self.coarse_points} / {self.coarse_iterations}")
        for name in ("max_landmark_mm", "max_region_mm"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"{name}: expected > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return {"kind": self.kind, "check_axes": self.check_axes,
                "axes_margin": self.axes_margin, "coarse_points": self.coarse_points,
                "coarse_iterations": self.coarse_iterations,
                "face_refine": self.face_refine,
                "model_fit_iterations": self.model_fit_iterations, "nicp": self.nicp.to_dict(),
                "max_landmark_mm": self.max_landmark_mm, "max_region_mm": self.max_region_mm}


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class CoarseAlignment:
    """Result of :func:`coarse_alignment`.

    Attributes:
        reference_from_target: the similarity, mm.
        rms_mm: trimmed RMS distance of the target points to the reference's vertices
            after it (reference frame, mm).
    """

    reference_from_target: SimilarityTransform
    rms_mm: float


@dataclass(frozen=True)
class FrameCheck:
    """Result of :func:`check_frame`.

    Attributes:
        diagonal_mm: bounding-box diagonal of the target.
        alignment: the coarse alignment in the target's own frame.
        best_up, best_forward: the file axes of the best-fitting axis rotation.
        best_rms_mm: its trimmed RMS (``alignment.rms_mm`` when the own frame is best).
    """

    diagonal_mm: float
    alignment: CoarseAlignment
    best_up: str
    best_forward: str
    best_rms_mm: float


@dataclass(frozen=True, eq=False)
class AnnotationTransfer:
    """Result of :func:`transfer_annotations`.

    Attributes:
        landmarks: the carried landmarks on the target (barycentric).
        regions: name -> (R,) target vertex ids.
        kind: ``"head"`` or ``"face"``.
        registered: (V_ref, 3) the reference's (skin) vertices registered onto the
            target, mm, target frame.
        reference_faces: (F_ref, 3) their triangles.
        target_from_reference: the coarse similarity.
        coarse_rms_mm: its trimmed RMS.
        nicp_residual_mm: mean distance of the registered reference to the target over
            valid correspondences.
        landmark_offsets_mm: (L,) distance of each carried landmark's registered position
            to the target surface (what the snap moved it).
        dropped_landmarks: names not carried (past the target's boundary: off a face cut).
        seconds: wall time.
        guided: whether guide landmarks gave the coarse alignment.
        far_landmarks: names carried from farther than ``max_landmark_mm`` (worth a look
            on the picture).
        registered_landmarks: name -> (3,) mm, every reference landmark on the
            registered reference (carried or not), target frame.
    """

    landmarks: LandmarkSet
    regions: dict
    kind: str
    registered: np.ndarray
    reference_faces: np.ndarray
    target_from_reference: SimilarityTransform
    coarse_rms_mm: float
    nicp_residual_mm: float
    landmark_offsets_mm: np.ndarray
    dropped_landmarks: tuple[str, ...]
    seconds: float
    guided: bool = False
    far_landmarks: tuple[str, ...] = ()
    registered_landmarks: Mapping[str, np.ndarray] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-friendly facts for reports."""
        off = self.landmark_offsets_mm
        return {"kind": self.kind, "landmarks": len(self.landmarks),
                "regions": {k: int(len(v)) for k, v in self.regions.items()},
                "coarse_rms_mm": self.coarse_rms_mm,
                "nicp_residual_mm": self.nicp_residual_mm,
                "landmark_snap_mm": {"mean": float(off.mean()) if off.size else 0.0,
                                     "max": float(off.max()) if off.size else 0.0},
                "dropped_landmarks": list(self.dropped_landmarks),
                "far_landmarks": list(self.far_landmarks),
                "scale_target_per_reference": self.target_from_reference.scale,
                "coarse_alignment": "guide landmarks" if self.guided else "surfaces",
                "seconds": self.seconds}


# --------------------------------------------------------------------------- steps
def _sample_ids(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(np.int64))


def coarse_alignment(target_points: object, reference_points: object, *,
                     rotation: object | None = None, iterations: int = 40,
                     keep: float = 0.7, scale_range: float = 0.35) -> CoarseAlignment:
    """Trimmed similarity ICP of ``target_points`` onto ``reference_points``.

    Besl & McKay (1992) point-to-point ICP; each iteration pairs every target point with
    its nearest reference point, keeps the ``keep`` share of closest pairs (trimmed ICP,
    Chetverikov et al. 2002) and fits the similarity by Umeyama (1991). Started from the
    better of two translations: centroid onto centroid and most forward (+z) point onto
    most forward point, after ``rotation``. The scale stays within ``1 ± scale_range`` (both
    are in mm), so a trimmed fit cannot shrink the target into a patch.

    Args:
        target_points: (P, 3) mm, target frame.
        reference_points: (Q, 3) mm, reference frame.
        rotation: (3, 3) start rotation (default identity).

    Returns:
        :class:`CoarseAlignment` (``reference_from_target``).
    """
    from scipy.spatial import cKDTree

    x = as_array(target_points, "target_points", shape=(None, 3))
    y = as_array(reference_points, "reference_points", shape=(None, 3))
    r0 = np.eye(3) if rotation is None else as_array(rotation, "rotation", shape=(3, 3))
    tree = cKDTree(y)
    n_keep = max(3, int(keep * len(x)))
    xr = x @ r0.T
    starts = [y.mean(0) - xr.mean(0), y[y[:, 2].argmax()] - xr[xr[:, 2].argmax()]]
    best = None
    for t0 in starts:
        t = SimilarityTransform(r0, t0, 1.0)
        for _ in range(iterations):
            xt = t.apply(x)
            d, j = tree.query(xt)
            order = np.argsort(d)[:n_keep]
            t_new = procrustes(x[order], y[j[order]], scale=True)
            s = float(np.clip(t_new.scale, 1.0 - scale_range, 1.0 + scale_range))
            if s != t_new.scale:   # keep the rotation, re-solve the translation
                mx, my = x[order].mean(0), y[j[order]].mean(0)
                t_new = SimilarityTransform(t_new.rotation, my - s * t_new.rotation @ mx, s)
            change = float(np.abs(t_new.apply(x[:50]) - t.apply(x[:50])).max())
            t = t_new
            if change < 1e-3:
                break
        d, _ = tree.query(t.apply(x))
        rms = float(np.sqrt(np.mean(np.sort(d)[:n_keep] ** 2)))
        if best is None or rms < best.rms_mm:
            best = CoarseAlignment(t, rms)
    return best


def _refine(source: np.ndarray, target: np.ndarray, start: SimilarityTransform,
            iterations: int, keep: float = 0.9) -> CoarseAlignment:
    """Trimmed similarity ICP of ``source`` onto ``target`` points from ``start``
    (``target_from_source``, returned as ``CoarseAlignment.reference_from_target``)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(target)
    t = start
    n_keep = max(3, int(keep * len(source)))
    for _ in range(iterations):
        d, j = tree.query(t.apply(source))
        order = np.argsort(d)[:n_keep]
        t_new = procrustes(source[order], target[j[order]], scale=True)
        change = float(np.abs(t_new.apply(source[:50]) - t.apply(source[:50])).max())
        t = t_new
        if change < 1e-3:
            break
    d, _ = tree.query(t.apply(source))
    return CoarseAlignment(t, float(np.sqrt(np.mean(np.sort(d)[:n_keep] ** 2))))


def check_frame(target: Mesh, reference_points: object, *,
                config: TransferConfig | None = None) -> FrameCheck:
    """Check that ``target`` is in mm, +y up, +z forward; raise :class:`FrameError` if not.

    Units: the bounding-box diagonal must lie in :data:`HEAD_DIAGONAL_MM`; a diagonal 10
    or 1000 times too small names ``--scale 10`` / ``--scale 1000``. Axes: the coarse
    alignment onto the reference (:func:`coarse_alignment`) under each of
    :data:`AXIS_ROTATIONS`; when the best other rotation's trimmed RMS is below
    ``config.axes_margin`` × the own frame's, the error names its up and forward axes.

    Args:
        target: the model's mean, mm.
        reference_points: (Q, 3) the reference's vertices, mm, headrecon's frame.
    """
    cfg = config or TransferConfig()
    v = target.vertices
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    lo, hi = HEAD_DIAGONAL_MM
    if not lo <= diag <= hi:
        hint = ""
        for factor, unit in ((10.0, "cm"), (1000.0, "m"), (25.4, "inches")):
            if lo <= diag * factor <= hi:
                hint = f"; it looks like {unit}: pass --scale {factor:g}"
                break
        raise FrameError(f"mean shape: expected a head or face in mm (bounding-box diagonal "
                         f"{lo:.0f}..{hi:.0f} mm), got {diag:.4g}{hint}")
    ids = _sample_ids(len(v), cfg.coarse_points)
    pts = v[ids]
    own = coarse_alignment(pts, reference_points, iterations=cfg.coarse_iterations)
    best = ("+y", "+z", own.rms_mm)
    if cfg.check_axes:
        for up, fwd, r in AXIS_ROTATIONS[1:]:
            a = coarse_alignment(pts, reference_points, rotation=r,
                                 iterations=min(cfg.coarse_iterations, 20))
            if a.rms_mm < best[2]:
                best = (up, fwd, a.rms_mm)
        if best[:2] != ("+y", "+z") and best[2] < cfg.axes_margin * own.rms_mm:
            raise FrameError(
                f"mean shape: expected +y up and +z forward (headrecon's frame), got a "
                f"surface that fits the reference head best with up = {best[0]} and forward "
                f"= {best[1]} (trimmed RMS {best[2]:.1f} mm against {own.rms_mm:.1f} mm as "
                f"it is): pass --up={best[0]} --forward={best[1]}")
    return FrameCheck(diag, own, best[0], best[1], best[2])


def model_kind(target: Mesh) -> str:
    """``"head"`` when the surface has a back of the head, else ``"face"``.

    The back: the share of the area in the rearmost quarter of the depth (z) whose normal
    is within 60° of ±z (orientation of the triangles does not matter); above 4 % it is a
    head (a face cut has only its sides there). Frame: +y up, +z forward.
    """
    v, f = target.vertices, target.faces
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    nz = np.abs(n[:, 2]) / np.maximum(2 * area, 1e-12)
    z = tri[:, :, 2].mean(1)
    z0, z1 = v[:, 2].min(), v[:, 2].max()
    back = (z < z0 + 0.25 * (z1 - z0)) & (nz > 0.5)
    return "head" if area[back].sum() > 0.04 * area.sum() else "face"


_FACE_REGIONS = ("face_inner",)
_HEAD_REGIONS = ("face", "face_inner", "cranium", "ears", "neck")


def _reference_surface(reference: Model) -> Model:
    """The reference restricted to its outer surface (its ``skin`` region when it has one:
    ICT-FaceKit's eyeballs, teeth... are left out)."""
    if "skin" not in reference.regions:
        return reference
    return reference.marginal(reference.regions["skin"], name=reference.info.name)


def _guided_similarity(reference_points: np.ndarray, guide: np.ndarray,
                       keep: float = 0.8) -> SimilarityTransform:
    """``target_from_reference`` of paired landmarks, the worst ``1 - keep`` dropped once
    (a detector's outliers)."""
    return trimmed_procrustes(reference_points, guide, keep=keep, rounds=1,
                              min_points=4).transform


def transfer_annotations(reference: Model, target: Mesh, *,
                         guide_landmarks: Mapping[str, object] | None = None,
                         config: TransferConfig | None = None) -> AnnotationTransfer:
    """The reference's landmarks and regions carried onto ``target`` (steps in the module
    docstring).

    Args:
        reference: an annotated head model (iBUG-68, ear points, regions face, face_inner,
            cranium, ears, neck), mm, +y up, +z forward; its mean is used.
        target: the mean surface to annotate, mm, +y up, +z forward (checked).
        guide_landmarks: optional name -> (3,) mm points found on the target (e.g. by
            rendering it and detecting the face,
            :func:`headrecon.render.scan_landmarks.scan_landmarks`); the inner iBUG
            points (18-68) among them replace the surface-only coarse alignment by a
            similarity of the reference's landmarks onto them (the surfaces of two
            different heads leave that alignment ambiguous by a centimetre: measured
            in docs/guide/own-model.md). They do not pull the shape.
        config: :class:`TransferConfig`.

    Returns:
        :class:`AnnotationTransfer`.

    Raises:
        FrameError: the target is not in mm or not +y up, +z forward.

    Example:
        >>> t = transfer_annotations(default_models().head_model, model.template)  # doctest: +SKIP
        >>> model.replace(landmarks=t.landmarks, regions=t.regions)  # doctest: +SKIP
    """
    t0 = time.perf_counter()
    cfg = config or TransferConfig()
    if not isinstance(target, Mesh):
        raise InvalidInputError(f"target: expected a Mesh, got {type(target).__name__}")
    check_faces(target.faces, target.n_vertices)
    ref = _reference_surface(reference)
    rv, rf, rlm, rregions = ref.shape.mean, ref.faces, ref.landmarks, ref.regions
    ibug = [n for n in rlm.names if n.startswith("ibug")]
    if len(ibug) < 3:
        raise InvalidInputError(f"reference: expected iBUG-68 landmarks, got {len(ibug)}")
    frame = check_frame(target, rv, config=cfg)
    kind = model_kind(target) if cfg.kind == "auto" else cfg.kind
    target_from_ref = frame.alignment.reference_from_target.inverse()
    guided = [n for n in ibug if int(n[4:]) >= 18 and guide_landmarks and n in guide_landmarks]
    if len(guided) >= 6:
        g = np.array([np.asarray(guide_landmarks[n], dtype=np.float64) for n in guided])
        target_from_ref = _guided_similarity(rlm.subset(guided).positions(rv), g)
    elif guide_landmarks:
        log.warning("transfer: %d inner iBUG guide landmarks (need 6): aligning by the "
                    "surfaces only", len(guided))
    log.info("transfer: %s, coarse RMS %.2f mm, scale %.3f", kind, frame.alignment.rms_mm,
             target_from_ref.scale)
    if cfg.face_refine and "face" in rregions:
        # the face decides where the landmarks go: the similarity again, from the
        # reference's face onto the target (every face vertex has a match on a head or
        # a face cut; the necks and shoulders that the whole-surface fit weighed do not)
        face_ids = rregions["face"]
        target_from_ref = _refine(rv[face_ids], target.vertices, target_from_ref,
                                  cfg.coarse_iterations).reference_from_target
    src = target_from_ref.apply(rv)
    if cfg.model_fit_iterations:
        # the reference model's closest instance first (its modes explain most of the
        # difference between two heads, NICP the rest); its landmarks only hold the
        # coarse similarity (weight 1e-3: they do not pull the shape)
        from .quality import fit_model_to_scan

        lm = rlm.subset(ibug)
        src = fit_model_to_scan(ref, target.vertices, target.faces, lm,
                                target_from_ref.apply(lm.positions(rv)),
                                iterations=cfg.model_fit_iterations, landmark_weight=1e-3)
    res = nricp(src, rf, target.vertices, target.faces, config=cfg.nicp)
    reg = np.asarray(res.vertices)

    # landmarks: registered reference positions -> closest target surface points
    index = SurfaceIndex(target.vertices, target.faces)
    cp = index.query(rlm.positions(reg))
    on_boundary = np.zeros(target.n_vertices, bool)
    on_boundary[boundary_vertices(target.faces, target.n_vertices)] = True
    tri = target.faces[cp.face_ids]
    touches = (on_boundary[tri] & (cp.barycentric > 1e-6)).any(1)
    wanted = [n.startswith("ibug") or (kind == "head" and n.startswith("ear_"))
              for n in rlm.names]
    # on the boundary *and* off the surface: past the edge of a face cut (an ear point);
    # a landmark at a hole's rim (an eye corner of a head with open eyes) stays
    # (a head has no edge to be past: its holes are eyes, mouth and the neck's cut)
    off_edge = touches & (cp.distances > 1.5) & (kind == "face")
    # a point farther than max_landmark_mm that is not past an edge (a nose ridge, an
    # inner lip of a reference that fits less well) is still carried, and named
    far_mask = (cp.distances > cfg.max_landmark_mm) & ~off_edge & np.array(wanted, bool)
    keep = ~off_edge & np.array(wanted, bool)
    names = tuple(n for n, k in zip(rlm.names, keep, strict=True) if k)
    dropped = tuple(n for n, k, w in zip(rlm.names, keep, wanted, strict=True) if w and not k)
    far = tuple(n for n, f in zip(rlm.names, far_mask, strict=True) if f)
    if far:
        log.warning("transfer: %d landmarks snapped from farther than %.0f mm: %s", len(far),
                    cfg.max_landmark_mm, ", ".join(far))
    landmarks = LandmarkSet(names, tri[keep], cp.barycentric[keep])

    # regions: nearest registered reference vertex
    from scipy.spatial import cKDTree

    d, j = cKDTree(reg).query(target.vertices)
    near = d <= cfg.max_region_mm
    regions = {}
    for name in (_HEAD_REGIONS if kind == "head" else _FACE_REGIONS):
        if name not in rregions:
            continue
        mask = np.zeros(len(reg), bool)
        mask[rregions[name]] = True
        ids = np.flatnonzero(mask[j] & near)
        if ids.size:
            regions[name] = ids
    if kind == "face":
        regions["face"] = np.arange(target.n_vertices)
    return AnnotationTransfer(
        guided=len(guided) >= 6,
        registered_landmarks=dict(zip(rlm.names, rlm.positions(reg), strict=True)),
        landmarks=landmarks, regions=regions, kind=kind, registered=reg, reference_faces=rf,
        target_from_reference=target_from_ref, coarse_rms_mm=frame.alignment.rms_mm,
        nicp_residual_mm=float(res.residual), landmark_offsets_mm=cp.distances[keep],
        dropped_landmarks=dropped, far_landmarks=far, seconds=time.perf_counter() - t0)
