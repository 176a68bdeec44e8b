"""Fit a model to a photo: face detection, landmarks, then :func:`fit`.

Two landmark schemes (``landmarks=``):

* ``"dense"``: the detector's 468 face-mesh points through the model's dense
  correspondence (:func:`headrecon.fitting.dense.dense_map_for`: a committed, cached or
  freshly built map), each weighted by its measured 2D error covariance;
* ``"ibug68"``: the 68 iBUG points derived from the face mesh, matched to the model's own
  iBUG landmarks, with the dynamic jaw contour.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace

import numpy as np

from ..errors import InvalidInputError
from ..landmarks import IBUG68, LandmarkSet
from ..model import Model
from ..morphable import MorphableModel
from .config import FitConfig
from .fitter import FitResult, FitTarget, fit

__all__ = ["NoFaceError", "ImageFit", "fit_image", "refit_with_points", "LANDMARK_SCHEMES",
           "DEFAULT_LANDMARKS"]

LANDMARK_SCHEMES = ("dense", "ibug68")
DEFAULT_LANDMARKS = "dense"


class NoFaceError(InvalidInputError):
    """The face detector found no face in an image."""


@dataclass(frozen=True, eq=False)
class ImageFit:
    """A photo's fit.

    Attributes:
        result: the :class:`FitResult` (batch of one).
        landmarks: the detector's :class:`headrecon.landmarks2d.FaceLandmarks` used.
        image: (H, W, 3) uint8 RGB.
        seconds: ``{"detect": ..., "fit": ...}`` wall time of the two stages.
        scheme: the landmark scheme used (``"dense"`` or ``"ibug68"``).
        point_ids: (L,) the face-mesh points used (dense), else the iBUG indices 0..67.
        target: the :class:`FitTarget` fitted; ``extra_landmarks`` the landmark
            definitions it needed beyond the model's (the dense map's), for
            :func:`refit_with_points`.
        artifacts: the stored artifacts the fit used (``Artifact.to_dict()``: the dense
            map), listed in ``fit.json``.
    """

    result: FitResult
    landmarks: object
    image: np.ndarray
    seconds: dict | None = None
    scheme: str = "ibug68"
    point_ids: np.ndarray | None = None
    target: FitTarget | None = None
    extra_landmarks: LandmarkSet | None = None
    artifacts: tuple = ()


def check_scheme(landmarks: str) -> str:
    if landmarks not in LANDMARK_SCHEMES:
        raise InvalidInputError(f"landmarks: expected one of {', '.join(LANDMARK_SCHEMES)}, "
                                f"got {landmarks!r}")
    return landmarks


DENSE_POINT_SETS = ("all", "features")


def dense_target(face, dense_map, image: np.ndarray | None = None, *,
                 size: tuple[int, int] | None = None, jaw_contour: bool = False,
                 jaw_sigma: float = 0.02, jaw: np.ndarray | None = None,
                 points: str = "all", error_modes: bool = True) -> FitTarget:
    """A :class:`FitTarget` of the detector's face-mesh points through ``dense_map``.

    Args:
        face: the detector's :class:`~headrecon.landmarks2d.FaceLandmarks` (or its
            (468, ≥2) points, px).
        dense_map: the model's :class:`~headrecon.fitting.dense.DenseMap`: its kept points,
            names and covariances (rescaled from the 468-point face size the map was
            measured in to the target's face size).
        jaw_contour: replace the face-oval points by the iBUG jaw points 1-17 derived from
            the same mesh (:func:`headrecon.landmarks2d.mesh_to_ibug68`), which the fit
            matches to the silhouette re-selected at every step (the dynamic contour);
            their noise is ``FitConfig.contour_sigma`` (``jaw_sigma`` for the fixed
            chin point). Off by default: on validation renders it gave worse poses
            (docs/fitting.md).
        jaw: (17, 2) px jaw points to use instead of those derived from the mesh (e.g.
            exact ones on a render).
        points: ``"all"`` the map's points; ``"features"`` only those of the lips, eyes,
            eyebrows and nose midline (:data:`headrecon.fitting.dense.DENSE_GROUPS`), where
            the mesh follows visible features rather than the network's shape prior.
        error_modes: use the map's correlated error modes where it has them
            (:func:`headrecon.fitting.dense.error_modes`; the covariances are then the
            independent rest, :attr:`DenseMap.mode_covariance`); False: the per-point
            covariances alone.
    """
    from ..landmarks2d import mesh_to_ibug68
    from .dense import DENSE_GROUPS, dense_face_size

    if points not in DENSE_POINT_SETS:
        raise InvalidInputError(f"points: expected one of {DENSE_POINT_SETS}, got {points!r}")
    raw = np.asarray(face.points if hasattr(face, "points") else face, np.float64)
    pts = raw[:, :2]
    ids = np.asarray(dense_map.point_ids)
    keep = ~np.isin(ids, DENSE_GROUPS["face_oval"]) if jaw_contour else np.ones(len(ids), bool)
    if points == "features":
        feats = [i for g, v in DENSE_GROUPS.items() if g != "face_oval" for i in v]
        keep &= np.isin(ids, feats)
    names = tuple(np.asarray(dense_map.landmarks().names)[keep])
    y = pts[ids[keep]]
    with_modes = error_modes and dense_map.modes is not None
    cov = (dense_map.mode_covariance if with_modes else dense_map.covariance)[keep]
    modes = dense_map.modes[keep] if with_modes else None
    if jaw_contour:
        jaw = mesh_to_ibug68(pts)[:17] if jaw is None else np.asarray(jaw, np.float64)
        y = np.concatenate([y, jaw])
        names = names + IBUG68[:17]
        cov = np.concatenate([cov, np.broadcast_to(np.eye(2) * jaw_sigma ** 2, (17, 2, 2))])
        if modes is not None:
            modes = np.concatenate([modes, np.zeros((17, 2, modes.shape[2]))])
    tg = FitTarget(y, image=image, size=size, names=names)
    ratio = dense_face_size(pts) / tg.face_size_px
    # MediaPipe's relative depth of the map's points (not of the swapped-in jaw points)
    depth = (raw[ids[keep], 2] if raw.shape[1] > 2 and not jaw_contour
             and np.isfinite(raw[ids[keep], 2]).all() else None)
    return FitTarget(y, image=image, size=size, names=names, covariance=cov * ratio ** 2,
                     error_modes=None if modes is None else modes * ratio, depth=depth)


def fit_image(image: np.ndarray, model: Model | MorphableModel, *,
              config: FitConfig | None = None, landmarks: str = DEFAULT_LANDMARKS,
              dense_map=None,
              landmarker_config=None,
              cache: str | os.PathLike[str] | None = None,
              name: str = "image", allow_initial_map: bool = False) -> ImageFit:
    """Detect the largest face in ``image`` ((H, W, 3) uint8 RGB), take its landmarks
    (:mod:`headrecon.landmarks2d`) and fit ``model`` to them.

    Args:
        landmarks: ``"dense"`` (default) or ``"ibug68"`` (module docstring).
        dense_map: the model's :class:`~headrecon.fitting.dense.DenseMap` (default
            :func:`~headrecon.fitting.dense.dense_map_for_landmarker`: the map refined on
            ``landmarker_config``'s detections, else the default face mesh's).
        landmarker_config: the face mesh network
            (:class:`headrecon.landmarks2d.LandmarkerConfig`; default the plain 468-point
            mesh, which ``reconstruct``'s noise calibrations were measured on; ``model=
            "attention"`` — ``headrecon fit``'s default, through its own dense maps —
            measured better on the benchmark renders and, with ``ibug68``, on the FRL
            photos, docs/fitting.md).
        allow_initial_map: without a refined dense map (and no ``dense_map`` given), fit
            through the unrefined NICP map (WARNING; the result's ``artifacts`` list it as
            ``dense-map-initial``) instead of raising.

    Raises:
        MissingArtifactError: dense landmarks, no refined map of the model and not
            ``allow_initial_map`` (the message names ``headrecon models dense-map``);
            raised before the detector runs.
        NoFaceError: no face was found (the message names ``name``).
    """
    from ..landmarks2d import as_rgb
    from ..landmarks2d import landmarks as detect

    check_scheme(landmarks)
    t0 = time.perf_counter()
    dmap = dense_map
    if landmarks == "dense" and dmap is None:  # before any work: a missing map stops here
        from .dense import dense_map_for_landmarker

        m = model.model if isinstance(model, MorphableModel) else model
        dmap = dense_map_for_landmarker(m, landmarker_config, cache_dir=cache,
                                        allow_initial_map=allow_initial_map)
    img = as_rgb(image)
    faces = detect(img, landmarker_config=landmarker_config, cache=cache)
    if not faces:
        raise NoFaceError(f"{name}: expected a face, the detector found none "
                          f"({img.shape[1]}x{img.shape[0]} px)")
    face = faces[0]
    extra = None
    used: tuple = ()
    if landmarks == "dense":
        target = dense_target(face, dmap, img)
        extra, ids = dmap.landmarks(), np.asarray(dmap.point_ids)
        used = () if dmap.artifact is None else (dict(dmap.artifact),)
    else:
        target = FitTarget(np.asarray(face.ibug68, dtype=np.float64), image=img, names=IBUG68)
        ids = np.arange(68)
    t1 = time.perf_counter()
    result = fit(model, target, config=config, landmarks=extra)
    return ImageFit(result, face, img, {"detect": t1 - t0, "fit": time.perf_counter() - t1},
                    scheme=landmarks, point_ids=ids, target=target, extra_landmarks=extra,
                    artifacts=used)


def refit_with_points(image_fit: ImageFit, model: Model | MorphableModel, names, pixels,
                      sigma: float, *, config: FitConfig | None = None) -> ImageFit:
    """``image_fit`` fitted again with more of the model's landmarks observed: ``names``
    (P landmarks of ``model``, e.g. its ear landmarks) at ``pixels`` (P, 2; NaN rows are
    left out), each with isotropic noise ``sigma`` in units of the original target's face
    size. The face points keep their covariances (rescaled to the larger target's face
    size, in which the fit measures them). Returns ``image_fit`` unchanged when no pixel
    is given or the target has no covariances (scheme ``"ibug68"``: its noise is the
    config's, with sliding groups).

    Raises:
        InvalidInputError: ``sigma`` not > 0.
    """
    if not sigma > 0:           # also NaN
        raise InvalidInputError(f"sigma: expected a noise > 0 face sizes, got {sigma}")
    from .dense import dense_face_size

    t = image_fit.target
    px = np.asarray(pixels, dtype=np.float64)
    use = np.isfinite(px).all(1)
    if t is None or t.covariance is None or not use.any():
        return image_fit
    t0 = time.perf_counter()
    y = np.concatenate([t.landmarks, px[use]])
    ratio = t.face_size_px / dense_face_size(y)
    n = int(use.sum())
    cov = np.concatenate([t.covariance, np.broadcast_to(np.eye(2) * sigma**2, (n, 2, 2))])
    modes = t.error_modes
    if modes is not None:
        modes = np.concatenate([modes, np.zeros((n, 2, modes.shape[2]))]) * ratio
    # the added points have no detector depth, so the refit has no depth term
    target = replace(t, landmarks=y, names=tuple(t.names) + tuple(np.asarray(names)[use]),
                     covariance=cov * ratio**2, error_modes=modes, depth=None)
    result = fit(model, target, config=config, landmarks=image_fit.extra_landmarks)
    seconds = dict(image_fit.seconds or {})
    seconds["refit"] = time.perf_counter() - t0
    return replace(image_fit, result=result, seconds=seconds, target=target)
