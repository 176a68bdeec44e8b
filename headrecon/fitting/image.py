"""Fit a model to a photo: face detection, iBUG-68 landmarks, then :func:`fit`."""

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

__all__ = ["NoFaceError", "ImageFit", "fit_image"]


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
    """

    result: FitResult
    landmarks: object
    image: np.ndarray
    seconds: dict | None = None


def fit_image(image: np.ndarray, model: Model | MorphableModel, *,
              config: FitConfig | None = None,
              cache: str | os.PathLike[str] | None = None,
              name: str = "image") -> ImageFit:
    """Detect the largest face in ``image`` ((H, W, 3) uint8 RGB), take its iBUG-68
    landmarks (:mod:`headrecon.landmarks2d`) and fit ``model`` to it.

    Raises:
        NoFaceError: no face was found (the message names ``name``).
    """
    from ..landmarks2d import as_rgb, landmarks

    t0 = time.perf_counter()
    img = as_rgb(image)
    faces = landmarks(img, cache=cache)
    if not faces:
        raise NoFaceError(f"{name}: expected a face, the detector found none "
                          f"({img.shape[1]}x{img.shape[0]} px)")
    face = faces[0]
    target = FitTarget(np.asarray(face.ibug68, dtype=np.float64), image=img, names=IBUG68)
    t1 = time.perf_counter()
    result = fit(model, target, config=config)
    return ImageFit(result, face, img, {"detect": t1 - t0, "fit": time.perf_counter() - t1})
