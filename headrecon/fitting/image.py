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
from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..landmarks import IBUG68
from ..model import Model
from ..morphable import MorphableModel
from .config import FitConfig
from .fitter import FitResult, FitTarget, fit

__all__ = ["NoFaceError", "ImageFit", "fit_image", "LANDMARK_SCHEMES", "DEFAULT_LANDMARKS"]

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
    """

    result: FitResult
    landmarks: object
    image: np.ndarray
    seconds: dict | None = None
    scheme: str = "ibug68"
    point_ids: np.ndarray | None = None


def check_scheme(landmarks: str) -> str:
    if landmarks not in LANDMARK_SCHEMES:
        raise InvalidInputError(f"landmarks: expected one of {', '.join(LANDMARK_SCHEMES)}, "
                                f"got {landmarks!r}")
    return landmarks


def dense_target(face, dense_map, image: np.ndarray | None = None, *,
                 size: tuple[int, int] | None = None) -> FitTarget:
    """A :class:`FitTarget` of the detector's face-mesh points (``face.points``, (468, ≥2)
    px) through ``dense_map``: its kept points, names and covariances (rescaled from the
    468-point face size the map was measured in to the kept points' face size)."""
    from .dense import dense_face_size

    pts = np.asarray(face.points if hasattr(face, "points") else face, np.float64)[:, :2]
    y = pts[dense_map.point_ids]
    tg = FitTarget(y, image=image, size=size, names=dense_map.landmarks().names)
    ratio = dense_face_size(pts) / tg.face_size_px
    return FitTarget(y, image=image, size=size, names=tg.names,
                     covariance=dense_map.covariance * ratio ** 2)


def fit_image(image: np.ndarray, model: Model | MorphableModel, *,
              config: FitConfig | None = None, landmarks: str = DEFAULT_LANDMARKS,
              dense_map=None,
              cache: str | os.PathLike[str] | None = None,
              name: str = "image") -> ImageFit:
    """Detect the largest face in ``image`` ((H, W, 3) uint8 RGB), take its landmarks
    (:mod:`headrecon.landmarks2d`) and fit ``model`` to them.

    Args:
        landmarks: ``"dense"`` (default) or ``"ibug68"`` (module docstring).
        dense_map: the model's :class:`~headrecon.fitting.dense.DenseMap` (default
            :func:`~headrecon.fitting.dense.dense_map_for` the model, cached in ``cache``).

    Raises:
        NoFaceError: no face was found (the message names ``name``).
    """
    from ..landmarks2d import as_rgb
    from ..landmarks2d import landmarks as detect

    check_scheme(landmarks)
    t0 = time.perf_counter()
    img = as_rgb(image)
    faces = detect(img, cache=cache)
    if not faces:
        raise NoFaceError(f"{name}: expected a face, the detector found none "
                          f"({img.shape[1]}x{img.shape[0]} px)")
    face = faces[0]
    extra = None
    if landmarks == "dense":
        from .dense import dense_map_for

        m = model.model if isinstance(model, MorphableModel) else model
        dmap = dense_map if dense_map is not None else dense_map_for(m, cache_dir=cache)
        target = dense_target(face, dmap, img)
        extra, ids = dmap.landmarks(), np.asarray(dmap.point_ids)
    else:
        target = FitTarget(np.asarray(face.ibug68, dtype=np.float64), image=img, names=IBUG68)
        ids = np.arange(68)
    t1 = time.perf_counter()
    result = fit(model, target, config=config, landmarks=extra)
    return ImageFit(result, face, img, {"detect": t1 - t0, "fit": time.perf_counter() - t1},
                    scheme=landmarks, point_ids=ids)
