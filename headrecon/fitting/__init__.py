"""Analysis-by-synthesis fitting of morphable models to images (core layer).

:func:`fit` / :func:`fit_iter` fit identity, expression, pose, focal length and SH
lighting to one or more images given their 2D landmarks (:class:`FitTarget`);
:func:`fit_image` adds face detection and landmarks. See :mod:`.fitter` for the energy
and the algorithm, :mod:`.linear` for the closed-form initialisation, :mod:`.contour` for
the dynamic jaw contour, :mod:`.visibility` and :mod:`.shading` for the pieces of the
photometric term.

Example:
    >>> from headrecon.fitting import FitConfig, FitTarget, fit             # doctest: +SKIP
    >>> res = fit(model, FitTarget(ibug68_px, image=photo), config=FitConfig())  # doctest: +SKIP
    >>> res.cameras[0].R, res.expression, res.losses["photometric"]          # doctest: +SKIP

kornia (the camera), OpenCV (PnP) and onnxruntime (landmarks) are imported when used.
"""

from ..camera import kornia_camera
from .config import FitConfig, pipeline_fit_config
from .contour import ContourLines, contour_lines, model_landmarks_2d, select_contour
from .fitter import (
    FIT_FORMAT_VERSION,
    TERMS,
    FitResult,
    FitState,
    FitTarget,
    fit,
    fit_iter,
)
from .image import ImageFit, NoFaceError, fit_image
from .linear import linear_landmark_fit
from .params import FitParams

__all__ = [
    "ContourLines",
    "FIT_FORMAT_VERSION",
    "FitConfig",
    "FitParams",
    "FitResult",
    "FitState",
    "FitTarget",
    "ImageFit",
    "NoFaceError",
    "TERMS",
    "contour_lines",
    "fit",
    "fit_image",
    "fit_iter",
    "kornia_camera",
    "linear_landmark_fit",
    "model_landmarks_2d",
    "pipeline_fit_config",
    "select_contour",
]
