"""Registration of a raw scan onto a model's template, and automatic failure detection.

:func:`register_scan` is the pipeline of LSFM (Booth et al., "A 3D Morphable Model learnt
from 10,000 faces", CVPR 2016, Sec. 3; IJCV 2018): landmarks on the scan -> similarity
alignment of the template's landmarks to them (Procrustes) -> landmark-guided
optimal-step NICP (Amberg et al. 2007, :func:`~headrecon.registration.nricp`) of the
model's mean onto the scan, with per-vertex stiffness weights and data weights that drop
clutter (distance and normal thresholds, the scan's open boundary) -> statistics of the
result -> a decision.

LSFM rejects failed registrations automatically (Sec. 3.3 of the 2016 paper: a classifier
on statistics of the fit). Here the statistics (:class:`QualityStatistics`) are
residuals, landmark agreement, coverage of the template by the scan, scan area the
registration leaves unexplained, stretch of the deformation, and distance from the
model's span; the decision (:func:`assess`) applies thresholds (:class:`QualityRules`),
which :func:`calibrate_rules` sets from registrations of known-good scans (a calibration
set made apart from any benchmark). Each failed rule is named in the decision's reasons.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Literal

import numpy as np

from .._validate import as_array, check_faces
from ..camera import axis_angle_to_matrix
from ..errors import InvalidInputError
from ..landmarks import IBUG68, LandmarkSet
from ..mesh import boundary_vertices, vertex_normals
from ..mesh import edges as mesh_edges
from .correspondence import OpenBoundary, SurfaceIndex
from .nricp import NICPConfig, NICPResult, nricp, stiffness_from_distance
from .procrustes import SimilarityTransform, procrustes, trimmed_procrustes

__all__ = [
    "QualityDecision",
    "QualityRules",
    "QualityStatistics",
    "ScanRegistration",
    "ScanRegistrationConfig",
    "assess",
    "calibrate_rules",
    "landmark_agreement",
    "quality_statistics",
    "register_scan",
    "scan_stiffness_weights",
]

log = logging.getLogger(__name__)

# NICP settings for raw scans after the model fit (init "model"): a short, stiff schedule
# (softer steps let the template slide along the smooth cranium: on synthetic scans,
# ending at stiffness 5 or 2 raised the error over observed vertices by 0.2-0.6 mm) and
# clutter rejection by distance (shoulders, a cap) besides normals and the open boundary.
# Landmarks weigh little here: the model fit has already placed the template, and
# automatic landmarks carry detector biases of a few mm (the jaw contour up to 15 mm);
# on synthetic raw scans with automatic landmarks, weight 2 gave 1.6-2.4 mm error over the
# observed vertices where 0.1 (with the fit's landmark weight decaying 1 -> 0.1) gave
# 0.2-1.2 mm (2026-12-20, /tmp experiments on two scans, seed 5; docs/scans.md).
SCAN_NICP = NICPConfig(
    stiffness=(50.0, 20.0, 10.0),
    landmark_weights=(0.1, 0.1, 0.1),
    max_iterations=5,
    distance_threshold=10.0,
    normal_threshold_deg=60.0,
    drop_boundary=True,
)


@dataclass(frozen=True, kw_only=True)
class ScanRegistrationConfig:
    """Settings of :func:`register_scan`.

    Attributes:
        nicp: the NICP settings (default :data:`SCAN_NICP`: clutter farther than 10 mm,
            normals more than 60° apart and the scan's open boundary are dropped).
        stiffness: per-vertex stiffness weights: ``"uniform"``, ``"face"`` (stiff inner
            face, ten times freer at the far end of the head:
            :func:`~headrecon.registration.stiffness_from_distance` from the nose tip,
            ``ibug31``) or a (V,) array > 0.
        min_landmarks: fewer shared landmarks than this is an error (alignment needs 3).
        coverage_mm: a template vertex is covered when its valid correspondence is closer.
        unexplained_mm: a scan point farther than this from the registration (and above
            the lower neck) is unexplained (template mm; times the fitted scale).
        chin_margin_mm: the unexplained fraction counts only scan points more than this
            above the chin (template mm, times the fitted scale; "above" along the head's
            centre-to-neck axis): the registered template's ``ibug09`` (menton), else its
            lowest iBUG-68 landmark; a model with neither falls back to ``neck_cut_mm``.
            ``None``: always the neck-end rule (the behaviour before 2026-12-22). The
            level is anchored on the head, not on the template's neck, whose length
            differs between models (the synthetic head's ``neck`` region is 86 mm long,
            ICT-FaceKit's 127 mm), so clutter below the head (shoulders, a torso, whose
            top in an upright posture is at or below the chin) is left out on every model,
            while a second head beside the first (side by side, about the same height)
            keeps most of its area above that level. Why 25 mm: (1) it lies between the
            chin and the lower lip (``ibug58`` is 37 mm above ``ibug09`` on the synthetic
            head's mean, 34 mm on ICT-FaceKit's), so of a second head only the part below
            its mouth (roughly the lowest 40 mm of a ~230 mm chin-to-crown head) is
            ignored; (2) it leaves 25 mm of room for clutter rising above the chin (a
            shoulder's top near the neck, a head pitched down, which lowers the chin
            towards the shoulders); (3) on the synthetic head (chin 54.4 mm above the end of
            its neck along that axis) it reproduces the old 80 mm neck cut within 1 mm
            (54.4 + 25 = 79.4), the model on which that cut was validated.
        neck_cut_mm: the fallback rule (no chin landmark, or ``chin_margin_mm=None``): scan
            points less than this above the end of the neck (along the head's
            centre-to-neck axis) are not tested (shoulders, a torso). Set for the
            synthetic head's short neck: on ICT-FaceKit (127 mm neck) shoulders lie above
            it and count as unexplained.
        scan_samples: scan points used for the unexplained fraction (an even stride).
        init: ``"model"``: NICP starts from the model instance fitted to the scan
            (:func:`fit_model_to_scan`, landmarks + closest points), ``"mean"``: from the
            landmark-aligned mean, as plain LSFM.
        model_iterations: closest-point iterations of the model fit.
        model_noise_mm: noise standard deviation of the model fit's posterior
            (probabilistic PCA prior on the coefficients).
        model_landmark_weight: (first, last) weight of the landmarks' rows in the model
            fit, against unit-weight closest-point rows, decaying geometrically over its
            iterations: the landmarks place the model, the surface then decides.
        landmark_outlier_mm: scan landmarks farther than this (template mm) from the
            model mean's after a trimmed similarity fit (refitted on the 80 % closest) are
            dropped before anything else (None: keep all; all are kept when fewer than
            ``min_landmarks`` would remain). Automatic landmarks now and
            then put a point on the wrong surface (an ear point 140 mm off on synthetic
            raw scans) and one such point ruins the landmark alignment; 20 mm is above
            the mean-to-head landmark differences of the synthetic default.
    """

    nicp: NICPConfig = SCAN_NICP
    stiffness: str | np.ndarray = "uniform"
    init: Literal["model", "mean"] = "model"
    model_iterations: int = 20
    model_noise_mm: float = 1.0
    landmark_outlier_mm: float | None = 20.0
    model_landmark_weight: tuple[float, float] = (1.0, 0.1)
    min_landmarks: int = 5
    coverage_mm: float = 3.0
    unexplained_mm: float = 12.0
    chin_margin_mm: float | None = 25.0
    neck_cut_mm: float = 80.0
    scan_samples: int = 6000

    def __post_init__(self) -> None:
        if isinstance(self.stiffness, str) and self.stiffness not in ("uniform", "face"):
            raise InvalidInputError(
                f"stiffness: expected 'uniform', 'face' or a (V,) array, got {self.stiffness!r}"
            )
        if self.init not in ("model", "mean"):
            raise InvalidInputError(f"init: expected 'model' or 'mean', got {self.init!r}")
        lw = tuple(float(x) for x in self.model_landmark_weight)
        if len(lw) != 2 or not min(lw) > 0:
            raise InvalidInputError(f"model_landmark_weight: expected (first, last) > 0, got "
                                    f"{self.model_landmark_weight}")
        object.__setattr__(self, "model_landmark_weight", lw)
        if self.model_iterations < 1 or not self.model_noise_mm > 0:
            raise InvalidInputError("model_iterations/model_noise_mm: expected >= 1 / > 0")
        if self.landmark_outlier_mm is not None and not self.landmark_outlier_mm > 0:
            raise InvalidInputError(f"landmark_outlier_mm: expected > 0 or None, got "
                                    f"{self.landmark_outlier_mm}")
        if self.min_landmarks < 3:
            raise InvalidInputError(f"min_landmarks: expected >= 3, got {self.min_landmarks}")
        if self.chin_margin_mm is not None and not math.isfinite(self.chin_margin_mm):
            raise InvalidInputError(f"chin_margin_mm: expected a finite number or None, got "
                                    f"{self.chin_margin_mm}")
        if not (self.coverage_mm > 0 and self.unexplained_mm > 0 and self.scan_samples > 0):
            raise InvalidInputError("coverage_mm/unexplained_mm/scan_samples: expected > 0")

    def to_dict(self) -> dict:
        s = self.stiffness
        return {"nicp": self.nicp.to_dict(),
                "stiffness": s if isinstance(s, str) else f"array({len(s)})",
                "init": self.init, "model_iterations": self.model_iterations,
                "model_noise_mm": self.model_noise_mm,
                "landmark_outlier_mm": self.landmark_outlier_mm,
                "model_landmark_weight": list(self.model_landmark_weight),
                "min_landmarks": self.min_landmarks, "coverage_mm": self.coverage_mm,
                "unexplained_mm": self.unexplained_mm,
                "chin_margin_mm": self.chin_margin_mm, "neck_cut_mm": self.neck_cut_mm,
                "scan_samples": self.scan_samples}


@dataclass(frozen=True)
class QualityStatistics:
    """Statistics of one registration (mm unless stated).

    Attributes:
        residual_mm: mean distance of the registered vertices with a valid correspondence
            to the scan.
        residual_p90_mm: 90th percentile of that distance.
        landmark_error_mm: median distance of the registered template's landmarks to the
            scan's, after NICP, over the inner-face iBUG points 18-68 when at least
            :data:`MIN_INNER_LANDMARKS` of them are used, else over all
            (:func:`landmark_agreement`).
        alignment_rms_mm: RMS of the similarity fit of the template's landmarks to the
            scan's (before NICP), in template units (divided by the fitted scale).
        scale: the fitted similarity scale (scan / template).
        coverage: fraction of template vertices with a valid correspondence within
            ``coverage_mm``.
        face_coverage: the same over the face (the ``face`` region, else the vertices
            within 80 mm of the nose tip).
        unexplained: fraction of scan points farther than ``unexplained_mm`` from the
            registration, counting only points more than ``chin_margin_mm`` above the
            registered chin (:func:`unexplained_cut`; clutter below the head does not count,
            a fused second head does).
        stretch_p95: 95th percentile over edges of ``|log(l / l_0)|``, edge length of the
            registration (divided by the scale) against the template's.
        model_residual_mm: mean per-vertex distance of the registration (similarity-aligned
            to the mean) to its projection onto the model's span.
        model_norm: ``||c|| / sqrt(K)`` of that projection's standard-normal coefficients
            (about 1 for a typical head).
    """

    residual_mm: float
    residual_p90_mm: float
    landmark_error_mm: float
    alignment_rms_mm: float
    scale: float
    coverage: float
    face_coverage: float
    unexplained: float
    stretch_p95: float
    model_residual_mm: float
    model_norm: float

    def to_dict(self) -> dict:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class ScanRegistration:
    """Result of :func:`register_scan`.

    Attributes:
        vertices: (V, 3) registered template, mm, scan frame.
        nicp: the :class:`~headrecon.registration.NICPResult`.
        landmark_names: the L landmarks used.
        statistics: :class:`QualityStatistics`.
    """

    vertices: np.ndarray
    nicp: NICPResult
    landmark_names: tuple[str, ...]
    statistics: QualityStatistics


def _face_ids(model) -> np.ndarray:
    if "face" in model.regions and len(model.regions["face"]):
        return np.asarray(model.regions["face"], np.int64)
    names = model.landmarks.names
    if "ibug31" not in names:
        return np.arange(model.n_vertices)
    nose = model.landmarks.positions(model.shape.mean)[names.index("ibug31")]
    return np.nonzero(np.linalg.norm(model.shape.mean - nose, axis=1) < 80.0)[0]


def _neck_direction(model, vertices: np.ndarray) -> np.ndarray:
    """Unit vector from the head's centre towards the neck's end (the ``neck`` region's
    centroid, else the open boundary's), in the frame of ``vertices`` (V, 3)."""
    if "neck" in model.regions and len(model.regions["neck"]):
        ids = np.asarray(model.regions["neck"], np.int64)
    else:
        ids = boundary_vertices(model.faces, model.n_vertices)
    if not len(ids):
        return np.array([0.0, -1.0, 0.0])
    d = vertices[ids].mean(0) - vertices.mean(0)
    n = float(np.linalg.norm(d))
    return d / n if n > 0 else np.array([0.0, -1.0, 0.0])


def _chin_index(model) -> int | None:
    """Index of the chin among ``model``'s landmarks: ``ibug09`` (menton), else the
    lowest iBUG-68 point along the neck axis of the mean, else None."""
    names = list(model.landmarks.names)
    if "ibug09" in names:
        return names.index("ibug09")
    ibug = set(IBUG68)
    face = [i for i, n in enumerate(names) if n in ibug]
    if not face:
        return None
    mean = model.shape.mean
    p = (model.landmarks.positions(mean)[face] - mean.mean(0)) @ _neck_direction(model, mean)
    return face[int(np.argmax(p))]


def unexplained_cut(model, vertices: np.ndarray, axis: np.ndarray, scale: float,
                    config: ScanRegistrationConfig | None = None) -> float:
    """The level along ``axis`` (unit, centre-to-neck, :func:`_neck_direction`), relative
    to the centroid of ``vertices`` (V, 3; the registration, scan frame), below which scan
    points do not count as unexplained: ``chin_margin_mm * scale`` above the registered
    chin, or (no chin landmark, ``chin_margin_mm=None``) ``neck_cut_mm * scale`` above the
    end of the neck (:class:`ScanRegistrationConfig`)."""
    cfg = config or ScanRegistrationConfig()
    centre = vertices.mean(0)
    chin = None if cfg.chin_margin_mm is None else _chin_index(model)
    if chin is None:
        return float(((vertices - centre) @ axis).max()) - cfg.neck_cut_mm * scale
    level = float((model.landmarks.positions(vertices)[chin] - centre) @ axis)
    return level - cfg.chin_margin_mm * scale


def scan_stiffness_weights(model, kind: str | np.ndarray) -> np.ndarray | None:
    """(V,) stiffness weights for :func:`register_scan` (``None``: uniform).

    ``"face"``: :func:`~headrecon.registration.stiffness_from_distance` from the nose tip
    of the mean (``ibug31``), 1 at the nose, 0.1 at the farthest vertex (smooth).
    """
    if isinstance(kind, str):
        if kind == "uniform":
            return None
        if kind == "face":
            names = model.landmarks.names
            if "ibug31" not in names:
                raise InvalidInputError("stiffness 'face': expected a model with landmark "
                                        f"ibug31 (the nose tip), got {len(names)} landmarks")
            nose = model.landmarks.positions(model.shape.mean)[names.index("ibug31")]
            return np.asarray(stiffness_from_distance(model.shape.mean, nose, inner=1.0,
                                                      outer=0.1))
        raise InvalidInputError(f"stiffness: expected 'uniform', 'face' or an array, got {kind!r}")
    w = as_array(kind, "stiffness weights", shape=(model.n_vertices,))
    if not (np.isfinite(w).all() and (w > 0).all()):
        raise InvalidInputError("stiffness weights: expected finite values > 0")
    return w


def register_scan(
    model,
    scan_vertices: object,
    scan_faces: object,
    scan_landmarks: Mapping[str, object],
    *,
    config: ScanRegistrationConfig | None = None,
) -> ScanRegistration:
    """Register a model's mean onto a raw scan and measure the result.

    Args:
        model: a :class:`~headrecon.Model` (its mean is deformed; its landmarks pair with
            the scan's by name).
        scan_vertices: (P, 3) mm, the scan's frame (any pose and scale).
        scan_faces: (Q, 3) int.
        scan_landmarks: name -> (3,) mm on the scan (e.g. ``"ibug31"``, ``"ear_left_01"``).
        config: :class:`ScanRegistrationConfig`.

    Returns:
        :class:`ScanRegistration` (vertices in the scan's frame).
    """
    cfg = config or ScanRegistrationConfig()
    sv = as_array(scan_vertices, "scan_vertices", shape=(None, 3))
    sf = check_faces(scan_faces, len(sv), "scan_faces")
    if not len(sf):
        raise InvalidInputError("scan_faces: expected at least one triangle, got none")
    own = model.landmarks
    names = tuple(n for n in own.names if n in scan_landmarks)
    if len(names) < cfg.min_landmarks:
        raise InvalidInputError(
            f"scan_landmarks: expected at least {cfg.min_landmarks} landmarks shared with the "
            f"model's ({list(own.names[:3])}...), got {len(names)}")
    idx = [own.names.index(n) for n in names]
    lms = LandmarkSet(names, own.triangles[idx], own.weights[idx])
    target_lm = np.stack([as_array(scan_landmarks[n], f"scan_landmarks[{n!r}]", shape=(3,))
                          for n in names])
    mean = model.shape.mean
    if cfg.landmark_outlier_mm is not None:
        keep = _landmark_inliers(lms.positions(mean), target_lm, cfg.landmark_outlier_mm)
        if keep.sum() < cfg.min_landmarks:
            # no consistent subset (not a head?): keep them all, the statistics will tell
            log.info("register_scan: only %d of %d landmarks agree with the model; all kept",
                     int(keep.sum()), len(names))
        elif not keep.all():
            log.info("register_scan: %d of %d landmarks dropped as outliers: %s",
                     int((~keep).sum()), len(names),
                     [n for n, k in zip(names, keep, strict=True) if not k])
            names = tuple(n for n, k in zip(names, keep, strict=True) if k)
            idx = [own.names.index(n) for n in names]
            lms = LandmarkSet(names, own.triangles[idx], own.weights[idx])
            target_lm = target_lm[keep]
    sw = scan_stiffness_weights(model, cfg.stiffness)
    nicp_cfg = cfg.nicp
    start = mean
    if cfg.init == "model":
        start = fit_model_to_scan(model, sv, sf, lms, target_lm, iterations=cfg.model_iterations,
                                  noise_mm=cfg.model_noise_mm,
                                  landmark_weight=cfg.model_landmark_weight)
        nicp_cfg = replace(cfg.nicp, initial_alignment="none")
    res = nricp(start, model.faces, sv, sf, source_landmarks=lms, target_landmarks=target_lm,
                stiffness_weights=sw, config=nicp_cfg)
    verts = np.asarray(res.vertices)
    stats = quality_statistics(model, verts, sv, sf, res, lms, target_lm, cfg)
    return ScanRegistration(verts, res, names, stats)


def _landmark_inliers(source: np.ndarray, target: np.ndarray, max_mm: float,
                      keep: float = 0.8, rounds: int = 3) -> np.ndarray:
    """(L,) bool: landmarks whose residual after a trimmed similarity fit of ``source``
    (L, 3) onto ``target`` (L, 3) is at most ``max_mm`` in ``source`` units.

    The similarity (Umeyama) is refitted ``rounds`` times on the ``keep`` share of the
    pairs with the smallest residuals (a least-trimmed-squares start that one far point
    cannot move)."""
    t = trimmed_procrustes(source, target, keep=keep, rounds=rounds).transform
    r = np.linalg.norm(t.apply(source) - target, axis=1) / t.scale
    return r <= max_mm


def fit_model_to_scan(model, scan_vertices: np.ndarray, scan_faces: np.ndarray,
                      landmarks: LandmarkSet, target_landmarks: np.ndarray, *,
                      iterations: int = 10, noise_mm: float = 1.0, tangential: float = 0.05,
                      robust_mm: float = 3.0, distance_mm: float = 12.0,
                      normal_deg: float = 60.0,
                      landmark_weight: float | tuple[float, float] = 1.0) -> np.ndarray:
    """The model instance closest to a scan, (V, 3) mm in the scan's frame.

    Alternates (as in ICP with a shape model, Blanz & Vetter 1999; Amberg et al. 2008):
    closest points of the current instance on the scan (dropping those on the scan's
    boundary, farther than ``distance_mm`` (tightened to ``robust_mm`` over the iterations)
    or with normals more than ``normal_deg`` apart; the rest weighted by Geman-McClure
    weights ``1 / (1 + (d / robust_mm)^2)`` of their distance, so that clutter next to the
    head (shoulders at the neck, a cap) pulls little), then the
    coefficients as the probabilistic-PCA posterior mean (Tipping & Bishop 1999) under
    point-to-plane distances to those points (Chen & Medioni 1992; point-to-point rows
    weighted by ``tangential`` keep the tangential drift in check) and the landmarks, all
    mapped into the model frame, solved jointly (one Gauss-Newton step) with a small
    similarity update. Starts from the similarity of the landmarks (Procrustes). The
    landmark rows are weighted by ``landmark_weight`` (a number, or (first, last) decaying
    geometrically over the iterations).
    """

    lw0, lw1 = ((float(landmark_weight),) * 2 if np.isscalar(landmark_weight)
                else tuple(float(x) for x in landmark_weight))
    if not (lw0 > 0 and lw1 > 0):
        raise InvalidInputError(f"landmark_weight: expected > 0, got {landmark_weight}")
    shape = model.shape
    a = shape.basis * shape.std  # (3V, K) = U diag(sqrt(lambda))
    mean = shape.mean
    lm_pos = landmarks.positions
    t = procrustes(lm_pos(mean), target_landmarks, scale=True)
    index = SurfaceIndex(scan_vertices, scan_faces)
    boundary = OpenBoundary.of(scan_faces, len(scan_vertices))
    tn = vertex_normals(scan_vertices, scan_faces)
    cos_thr = math.cos(math.radians(normal_deg))
    # landmark rows of the basis: a landmark is a barycentric mix of three vertices
    tri, w = landmarks.triangles, landmarks.weights
    a3 = a.reshape(model.n_vertices, 3, -1)
    a_lm = np.einsum("lk,lkdc->ldc", w, a3[tri]).reshape(-1, a.shape[1])
    k = a.shape[1]
    c = np.zeros(k)
    inst = mean
    for it in range(iterations):
        x = t.apply(inst)
        cp = index.query(x)
        valid = ~boundary.contains(cp)
        # tightened towards ``robust_mm`` (scan units) as the fit improves: clutter a few
        # mm off the head (a cap) stops pulling once the head is found
        frac = it / max(iterations - 1, 1)
        thr = distance_mm * (1 - frac) + robust_mm * t.scale * frac
        valid &= cp.distances <= thr
        sn = vertex_normals(x, model.faces)
        tnorm = np.einsum("pk,pkd->pd", cp.barycentric, tn[scan_faces[cp.face_ids]])
        tnorm /= np.maximum(np.linalg.norm(tnorm, axis=1, keepdims=True), 1e-300)
        valid &= np.einsum("pd,pd->p", sn, tnorm) >= cos_thr
        if valid.sum() < 10:
            break
        inv = t.inverse()
        ids = np.nonzero(valid)[0]
        q = inv.apply(cp.points[valid])  # model frame
        nq = tnorm[valid] @ t.rotation
        ql = inv.apply(target_landmarks)
        av = a3[ids]  # (P, 3, K)
        # Gauss-Newton on the coefficients and a small similarity G (rotation w, shift
        # tau, scale delta, about the centroid) applied in the model frame after them:
        # G(x) ~ x + w x (p - o) + tau + delta (p - o), p the current instance.
        o = inst.mean(0)
        pv = inst[ids] - o
        pl = lm_pos(inst) - o

        def pose_cols(p):  # (P, 3, 7): d x / d (w, tau, delta)
            cols = np.zeros((len(p), 3, 7))
            cols[:, 0, 1], cols[:, 0, 2] = p[:, 2], -p[:, 1]  # w x p = -[p]_x w
            cols[:, 1, 0], cols[:, 1, 2] = -p[:, 2], p[:, 0]
            cols[:, 2, 0], cols[:, 2, 1] = p[:, 1], -p[:, 0]
            cols[:, :, 3:6] = np.eye(3)
            cols[:, :, 6] = p
            return cols

        jv = np.concatenate([av, pose_cols(pv)], axis=2)  # (P, 3, K + 7)
        jl = np.concatenate([a_lm.reshape(-1, 3, k), pose_cols(pl)], axis=2)
        # point-to-plane rows n^T (m + J u - q), weak point-to-point rows (tangential)
        # and the landmarks' 3D rows
        # Geman-McClure weights (IRLS) of each point by its current distance, model mm
        r = cp.distances[valid] / t.scale
        sw = 1.0 / (1.0 + (r / robust_mm) ** 2)
        wl = lw0 * (lw1 / lw0) ** frac  # landmark weight, geometric from first to last
        rows = np.vstack([sw[:, None] * np.einsum("pd,pdk->pk", nq, jv),
                          tangential * np.repeat(sw, 3)[:, None] * jv.reshape(-1, k + 7),
                          wl * jl.reshape(-1, k + 7)])
        rhs = np.concatenate([sw * np.einsum("pd,pd->p", nq, q - mean[ids]),
                              tangential * np.repeat(sw, 3) * (q - mean[ids]).ravel(),
                              wl * (ql - lm_pos(mean)).ravel()])
        sigma2 = (noise_mm / t.scale) ** 2
        reg = np.concatenate([np.full(k, sigma2), np.full(7, 1e-9)])
        u = np.linalg.solve(rows.T @ rows + np.diag(reg), rows.T @ rhs)
        c, w_rot, tau, delta = u[:k], u[k:k + 3], u[k + 3:k + 6], float(u[k + 6])
        # a trust region on the pose step: a scan that is no head can send it far
        w_rot = w_rot * min(1.0, 0.2 / max(float(np.linalg.norm(w_rot)), 1e-12))
        delta = float(np.clip(delta, -0.2, 0.2))
        inst = mean + (a @ c).reshape(-1, 3)
        g_rot = axis_angle_to_matrix(w_rot)
        g = SimilarityTransform(g_rot, o + tau - (1 + delta) * g_rot @ o, 1.0 + delta)
        t = t.compose(g)
    return t.apply(inst)


# the inner-face iBUG-68 points (brows, nose, eyes, mouth): automatic landmarks are
# reliable there (median 1.3-2.1 mm on synthetic scans), unlike the jaw contour 1-17 and
# the ears (p90 ~11 mm, docs/scans.md)
INNER_LANDMARKS = frozenset(f"ibug{i:02d}" for i in range(18, 69))
MIN_INNER_LANDMARKS = 10


def landmark_agreement(errors: np.ndarray, names: Sequence[str]) -> float:
    """Landmark agreement of a registration, mm: the median of ``errors`` (L,) (each
    landmark's distance to its scan landmark) over the inner-face points
    (:data:`INNER_LANDMARKS`, by ``names``) when at least :data:`MIN_INNER_LANDMARKS` are
    among them, else over all; NaN when there are none.

    A median over the inner face ignores the few grossly wrong automatic points (jaw
    contour, ears) that made a mean reject good registrations, and still moves with a
    misregistered face: on the misaligned views of a 6 + 8 scan benchmark run it was
    8.0-8.9 mm against 1.7-3.1 mm on good scans, where the mean over all was 7.5-10.6
    against 4.0-5.0 mm. A misaligned view that does not carry the face leaves it low (2.7
    and 5.2 mm in the 8 + 8 run; the residuals caught those). 2026-12-20,
    ``benchmarks/raw_scans.py``, docs/scans.md.
    """
    e = np.asarray(errors, float)
    if len(e) != len(names):
        raise InvalidInputError(f"landmark errors: expected one per name ({len(names)}), "
                                f"got {len(e)}")
    inner = np.array([n in INNER_LANDMARKS for n in names], bool)
    if inner.sum() >= MIN_INNER_LANDMARKS:
        e = e[inner]
    return float(np.median(e)) if len(e) else float("nan")


def quality_statistics(model, vertices: np.ndarray, scan_vertices: np.ndarray,
                       scan_faces: np.ndarray, result: NICPResult, landmarks: LandmarkSet,
                       target_landmarks: np.ndarray,
                       config: ScanRegistrationConfig | None = None) -> QualityStatistics:
    """:class:`QualityStatistics` of a registration ``vertices`` (V, 3) mm (scan frame) of
    ``model``'s template onto a scan, from its NICP ``result``."""
    cfg = config or ScanRegistrationConfig()
    mean = model.shape.mean
    faces = model.faces
    d = result.distances
    valid = result.valid
    dv = d[valid] if valid.any() else np.array([np.inf])
    covered = valid & (d < cfg.coverage_mm)
    face = _face_ids(model)
    src_lm = landmarks.positions(mean)
    fit = procrustes(src_lm, target_landmarks, scale=True)
    s = fit.scale
    align_rms = float(np.sqrt(np.mean(np.sum((fit.apply(src_lm) - target_landmarks) ** 2, 1))))
    # stretch: edge lengths against the template's, scale removed
    e = mesh_edges(faces)
    l0 = np.linalg.norm(mean[e[:, 0]] - mean[e[:, 1]], axis=1)
    l1 = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1) / s
    ok = l0 > 1e-9
    stretch = np.abs(np.log(np.maximum(l1[ok], 1e-9) / l0[ok]))
    # unexplained scan area, above the chin (shoulders and a torso are below it)
    step = max(1, len(scan_vertices) // cfg.scan_samples)
    q = scan_vertices[::step]
    centre = vertices.mean(0)
    axis = _neck_direction(model, vertices)
    cut = unexplained_cut(model, vertices, axis, s, cfg)
    q = q[(q - centre) @ axis < cut]
    if len(q):
        cp = SurfaceIndex(vertices, faces).query(q)
        unexplained = float(np.sum(cp.distances > cfg.unexplained_mm * s)) / max(
            len(scan_vertices[::step]), 1)
    else:
        unexplained = 0.0
    # distance from the model's span (registration aligned back to the model frame)
    back = procrustes(vertices, mean, scale=True).apply(vertices)
    coef = model.shape.coefficients(back)
    proj = model.shape.instance(coef)
    model_res = float(np.linalg.norm(proj - back, axis=1).mean())
    return QualityStatistics(
        residual_mm=float(dv.mean()),
        residual_p90_mm=float(np.percentile(dv, 90)),
        landmark_error_mm=landmark_agreement(result.landmark_errors, landmarks.names),
        alignment_rms_mm=align_rms / s,
        scale=float(s),
        coverage=float(covered.mean()),
        face_coverage=float(covered[face].mean()),
        unexplained=unexplained,
        stretch_p95=float(np.percentile(stretch, 95)),
        model_residual_mm=model_res,
        model_norm=float(np.linalg.norm(coef) / math.sqrt(max(len(coef), 1))),
    )


# --------------------------------------------------------------------------- decisions
# statistic -> "max" (fails above the threshold) or "min" (fails below)
RULE_SENSE: dict[str, Literal["max", "min"]] = {
    "residual_mm": "max",
    "residual_p90_mm": "max",
    "landmark_error_mm": "max",
    "alignment_rms_mm": "max",
    "coverage": "min",
    "face_coverage": "min",
    "unexplained": "max",
    "stretch_p95": "max",
    "model_residual_mm": "max",
    "model_norm": "max",
}


# absolute room added to a calibrated threshold (units of each statistic)
_FLOOR = {"residual_mm": 0.05, "residual_p90_mm": 0.1, "landmark_error_mm": 0.2,
          "alignment_rms_mm": 0.2, "coverage": 0.02, "face_coverage": 0.02,
          "unexplained": 0.005, "stretch_p95": 0.02, "model_residual_mm": 0.1,
          "model_norm": 0.1}


@dataclass(frozen=True, kw_only=True)
class QualityRules:
    """Thresholds of :func:`assess`: a registration fails when any statistic is beyond its
    threshold (``None``: not tested). Statistics named in :data:`RULE_SENSE`.

    The defaults were set by :func:`calibrate_rules` (margin 0.25, level 0.95) on a
    calibration set of 16 synthetic raw scans of the synthetic default with automatic
    landmarks (``benchmarks/raw_scans.py --n 10 --broken 8 --calib-n 16 --skip
    timing,ict``, calibration seed 1000, 2026-12-22, docs/scans.md), rounded to two
    significant figures; they are for the synthetic head model: calibrate on good scans
    like your own, registered onto your model's template, for anything else (the
    thresholds of one model rejected both good ICT-FaceKit scans; docs/scans.md, "Your
    own model"). Measured with the neck-end cut; the same calibration rerun with the chin
    cut (``chin_margin_mm``, 2026-12-22) gave the same thresholds to three significant
    figures (benchmarks/results/raw_scans.md, "Measured after the change").
    """

    residual_mm: float | None = 1.2
    residual_p90_mm: float | None = 2.9
    landmark_error_mm: float | None = 4.1
    alignment_rms_mm: float | None = 9.4
    coverage: float | None = 0.40
    face_coverage: float | None = 0.64
    unexplained: float | None = 0.005
    stretch_p95: float | None = 0.43
    model_residual_mm: float | None = 3.9
    model_norm: float | None = 8.3
    source: str = "default"

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping) -> QualityRules:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInputError(f"quality rules: expected keys among {sorted(known)}, "
                                    f"got unknown {unknown}")
        return cls(**dict(data))


@dataclass(frozen=True)
class QualityDecision:
    """``status`` ``"ok"`` or ``"failed"``; ``reasons``: one line per failed rule."""

    status: str
    reasons: tuple[str, ...]


def assess(statistics: QualityStatistics | Mapping[str, float],
           rules: QualityRules | None = None) -> QualityDecision:
    """Apply ``rules`` to one registration's statistics."""
    r = rules or QualityRules()
    st = statistics.to_dict() if isinstance(statistics, QualityStatistics) else statistics
    reasons = []
    for name, sense in RULE_SENSE.items():
        thr = getattr(r, name)
        if thr is None or name not in st:
            continue
        v = float(st[name])
        if not math.isfinite(v):
            reasons.append(f"{name} is not finite")
        elif sense == "max" and v > thr:
            reasons.append(f"{name} {v:.3g} > {thr:.3g}")
        elif sense == "min" and v < thr:
            reasons.append(f"{name} {v:.3g} < {thr:.3g}")
    return QualityDecision("failed" if reasons else "ok", tuple(reasons))


def _prediction_factor(n: int, level: float) -> float:
    """Student-t one-sided prediction factor ``t_{n-1}(level) * sqrt(1 + 1/n)``: for n
    normal draws with sample mean m and standard deviation s, a new draw is below
    ``m + factor * s`` with probability ``level`` (mean and spread both estimated)."""
    from scipy.stats import t as student_t

    return float(student_t.ppf(level, n - 1) * math.sqrt(1.0 + 1.0 / n))


def calibrate_rules(good: Sequence[QualityStatistics | Mapping[str, float]], *,
                    margin: float = 0.25, level: float | None = 0.95,
                    source: str = "calibrated") -> QualityRules:
    """Thresholds from registrations of known-good scans, meant to pass new good scans.

    Two bounds per statistic, the looser one kept:

    * **a prediction bound** (``level`` not None): the good values are taken as
      log-normal for a "max" statistic (residuals, landmark agreement, stretch and the
      model distances are positive and right-skewed; when a good value is 0, as the
      unexplained fraction mostly is, the log of ``value + floor``, with the small
      absolute ``floor`` of :data:`_FLOOR`) and logit-normal for a "min" one (the
      coverages, fractions in (0, 1)). On that scale, with the sample mean ``m`` and
      standard deviation ``s`` of the n good values, the threshold is the one-sided
      Student-t prediction bound ``m + t_{n-1}(p) sqrt(1 + 1/n) s`` (``m - ...`` for
      "min"), mapped back: a new good registration from the same distribution passes
      with probability ``p`` per statistic, the uncertainty of ``m`` and ``s`` from n
      scans included. ``p = 1 - (1 - level) / k`` over the k statistics tested
      (Bonferroni; the default 0.95 over the 10 statistics: 0.995 each): a new good scan
      is rejected by any rule with probability at most ``1 - level`` under the model
      (less in practice: the residuals, coverages and model distances move together).
      A small calibration set gives wide thresholds, as it should (with 4 scans the
      factor is 6.5 standard deviations, with 16 scans 3.0): calibrate on 10 or
      more good scans, or the broken scans' statistics may fall inside. A few poorer
      good registrations widen it too: on 16 synthetic scans (residuals 0.12-0.30 mm,
      three 0.55-0.61 mm) the residual threshold became 1.16 mm, and misaligned views
      (0.58-0.89 mm) no longer failed the residual rules (2026-12-22, docs/scans.md).
    * **the worst good value** ``worst * (1 + margin) + floor`` ("max"; ``worst * (1 -
      margin) - floor`` for "min"): no registration of the calibration set fails, even
      one the distribution fits badly.

    Why: the worst of a few good scans plus a fixed margin (the rule before, ``level``
    None) does not generalise: its false-rejection rate on new good scans depends on the
    calibration set's size and on each statistic's spread (with 8 scans it rejected a
    new good scan whose residual was 2.6 times the worst calibration residual,
    docs/scans.md); the prediction bound scales with the spread actually seen and with
    the number of scans. How many broken scans are still caught is measured on a
    separate set (``benchmarks/raw_scans.py``).

    Args:
        good: statistics of registrations of good scans (at least 3).
        margin: relative room beyond the worst good value.
        level: the probability that a new good registration passes every rule (under
            the distributions above), in (0, 1); lower is tighter (more broken scans
            caught, more good ones rejected); None: the worst-good bound alone.
        source: recorded in the rules.
    """
    rows = [g.to_dict() if isinstance(g, QualityStatistics) else dict(g) for g in good]
    if len(rows) < 3:
        raise InvalidInputError(f"good: expected at least 3 registrations, got {len(rows)}")
    if not margin >= 0:
        raise InvalidInputError(f"margin: expected >= 0, got {margin}")
    if level is not None and not 0 < level < 1:
        raise InvalidInputError(f"level: expected in (0, 1) or None, got {level}")
    columns = {}
    for name in RULE_SENSE:
        vals = np.array([float(r[name]) for r in rows if name in r])
        columns[name] = vals[np.isfinite(vals)]
    tested = [n for n, v in columns.items() if len(v)]
    kw: dict[str, float | None] = {}
    for name, sense in RULE_SENSE.items():
        vals = columns[name]
        if not len(vals):
            kw[name] = None
            continue
        floor = _FLOOR.get(name, 0.0)
        if sense == "max":
            thr = float(vals.max() * (1 + margin) + floor)
        else:
            thr = float(vals.min() * (1 - margin) - floor)
        if level is not None and len(vals) >= 3:
            k = _prediction_factor(len(vals), 1.0 - (1.0 - level) / len(tested))
            if sense == "max":
                # log-normal; shifted by the floor when a good value is 0 (unexplained)
                shift = 0.0 if (vals > 0).all() else floor
                if (vals + shift > 0).all():
                    x = np.log(vals + shift)
                    thr = max(thr, float(np.exp(x.mean() + k * x.std(ddof=1)) - shift))
            else:
                v = np.clip(vals, 1e-6, 1 - 1e-6)
                x = np.log(v / (1 - v))
                bound = float(1.0 / (1.0 + np.exp(-(x.mean() - k * x.std(ddof=1)))))
                thr = min(thr, bound)
        kw[name] = thr
    return QualityRules(**kw, source=source)
