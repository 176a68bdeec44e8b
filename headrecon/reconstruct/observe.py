"""The regressor's inputs from one photo: the face fit, the ear landmarks, and the fit again
with the detected ear points (shared by :func:`headrecon.reconstruct.reconstruct` and the
noise calibration's :func:`headrecon.reconstruct.noise.observe_views`, so that the noise is
measured on exactly what the pipeline feeds the regressor).

The first fit sees only the face, so its ears — and the camera's depth and scale, which
place them — are the face's extrapolation; the ear network then finds the ear in the photo
where that fit says it is. Fitting once more with the visible ear's detected points added
(:func:`headrecon.fitting.image.refit_with_points`, isotropic noise
:data:`EAR_REFIT_SIGMA` face sizes, the face points unchanged) puts the fitted model's
ears, pose and scale where the photo shows them; the ears are then lifted again with the
new fit. Measured (benchmarks/results/regression_noise.md, "Fitting again with the ears",
each model with
its calibration re-fitted on this pipeline): on the FRL London photos the predicted head's
ears land 0.081 → 0.069 outer-eye-corner distances from the hand-placed points with the
synthetic default and 0.068 → 0.055 with ICT-FaceKit, while on the synthetic renders the
AUC moves 0.817 → 0.811 (30 views).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from ..model import Model

if TYPE_CHECKING:
    from ..ears import EarLandmarks2D, EarLandmarks3D
    from ..fitting.image import ImageFit

__all__ = ["EAR_REFIT_SIGMA", "FaceAndEars", "detected_ear_pixels", "fit_face_and_ears"]

log = logging.getLogger(__name__)

#: Noise of the detected ear points in the second fit, in face sizes (the face size of the
#: first fit's target). The ear network's error on renders is 0.019-0.039 of the
#: outer-eye-corner distance (docs/ears.md), about 0.01-0.02 face sizes.
EAR_REFIT_SIGMA = 0.01


@dataclass(frozen=True, eq=False)
class FaceAndEars:
    """What the regressor is fed from one photo.

    Attributes:
        fit: the final :class:`~headrecon.fitting.image.ImageFit` (with the ear points
            when they were found and the refit is on, else the face-only fit).
        first: the face-only fit (the landmark fit alone when a photometric stage was
            asked for and ``fit`` is the second fit, which has it).
        detections: the 2D ear landmarks (``None``: no ear was visible).
        lifted: the 3D ear landmarks lifted with ``fit`` (``None`` as ``detections``).
    """

    fit: ImageFit
    first: ImageFit
    detections: EarLandmarks2D | None = None
    lifted: EarLandmarks3D | None = None


def detected_ear_pixels(detections, lifted) -> tuple[tuple[str, ...], np.ndarray]:
    """The detected ear points fit to observe: (names, (40, 2) pixels) in the detections'
    order, NaN where a point was hidden under the fitted camera, its ear not detected, or
    the ear replaced by the mirror image of the other."""
    keep = detections.visible & detections.detected[:, None] & ~lifted.mirrored[:, None]
    px = np.where(keep[..., None], detections.points, np.nan).reshape(-1, 2)
    return tuple(np.asarray(detections.names).reshape(-1)), px


def fit_face_and_ears(
    image: np.ndarray,
    model: Model,
    *,
    fit_model=None,
    fit_config=None,
    landmarks: str | None = None,
    landmarker_config=None,
    cache: str | os.PathLike[str] | None = None,
    name: str = "image",
    ear_config=None,
    refit_sigma: float | None = EAR_REFIT_SIGMA,
    allow_initial_map: bool = False,
) -> FaceAndEars:
    """Fit ``model`` to the face in ``image``, find and lift its ears and, with
    ``refit_sigma`` (face sizes; ``None`` or 0: off), fit again with the detected ear
    points and lift the ears with that fit.

    Args:
        fit_model: what is fitted (e.g. a :class:`~headrecon.morphable.MorphableModel` on
            a device; default ``model``).
        allow_initial_map: dense landmarks without a refined dense map fit through the
            unrefined one (:func:`headrecon.fitting.dense.dense_map_for`) instead of
            raising :class:`~headrecon.errors.MissingArtifactError`.

    Raises:
        headrecon.fitting.image.NoFaceError: no face in the photo.
    """
    from ..ears import NoVisibleEarError, ear_landmarks
    from ..ears.pipeline import lift_ear_landmarks
    from ..fitting import fit, fit_image
    from ..fitting.image import DEFAULT_LANDMARKS, refit_with_points

    fit_model = model if fit_model is None else fit_model
    photometric = fit_config is not None and fit_config.iterations > 0
    # With a photometric stage and a second fit to come, the first fit (which only places
    # the ear crops and lifts the ears when there is no second fit) is the landmark fit:
    # the stage runs once, in the fit that is kept.
    first_config = (replace(fit_config, iterations=0) if photometric and refit_sigma
                    else fit_config)
    first = fit_image(image, fit_model, config=first_config,
                      landmarks=landmarks or DEFAULT_LANDMARKS,
                      landmarker_config=landmarker_config, cache=cache, name=name,
                      allow_initial_map=allow_initial_map)
    kw = {} if ear_config is None else {"config": ear_config}

    def full(f):
        """``f`` itself, or (when its fit skipped the photometric stage) fitted again to
        its target with it."""
        if first_config is fit_config:
            return f
        result = fit(fit_model, f.target, config=fit_config, landmarks=f.extra_landmarks)
        return replace(f, result=result)

    ear_fit = first   # the fit the ears were found and lifted with
    try:
        det, lifted = ear_landmarks(image, first.result, model, **kw)
    except NoVisibleEarError:
        log.warning("%s: no ear visible; regressing from the fitted model's ears", name)
        first = full(first)
        return FaceAndEars(first, first)
    fitted = first
    if refit_sigma:
        names, px = detected_ear_pixels(det, lifted)
        fitted = refit_with_points(first, fit_model, names, px, refit_sigma,
                                   config=fit_config)
        if fitted is first:  # no ear point to add: the first fit is kept, with its stage
            fitted = first = full(first)
        if fitted.result is not ear_fit.result:  # lift with the fit that is kept
            lifted = lift_ear_landmarks(det, fitted.result, model, **kw)
    return FaceAndEars(fitted, first, det, lifted)
