"""Ear landmarks: definitions on each template, a 2D ear-landmark network (ONNX), lifting
to 3D with the fitted camera and mesh, and mirroring of the occluded ear (paper Sec. 5).

See ``docs/ears.md``. Importing this package needs only numpy and torch; onnxruntime,
OpenCV and scipy are imported when used.
"""

from .crop import CROP_MARGIN, CROP_SIZE, EarCrop, crop_from_points
from .definitions import (
    EAR_POINTS,
    EAR_SIDES,
    FRL_EAR_INDICES,
    N_EAR_POINTS,
    EarPoint,
    ear_landmarks_from_geometry,
    ear_names,
    ensure_ear_landmarks,
    head_frame,
    ict_ear_landmarks,
    with_ear_landmarks,
)
from .geometry import (
    IBUG68_MIRROR,
    SagittalMirror,
    backproject,
    cast_rays,
    points_visible,
    sagittal_mirror,
)
from .landmarker import EarLandmarker, find_ear_model
from .pipeline import (
    EarConfig,
    EarLandmarks2D,
    EarLandmarks3D,
    NoVisibleEarError,
    detect_ear_landmarks,
    ear_landmarks,
    head_yaw_deg,
    lift_ear_landmarks,
)

__all__ = [
    "CROP_MARGIN",
    "CROP_SIZE",
    "EAR_POINTS",
    "EAR_SIDES",
    "FRL_EAR_INDICES",
    "IBUG68_MIRROR",
    "N_EAR_POINTS",
    "EarConfig",
    "EarCrop",
    "EarLandmarker",
    "EarLandmarks2D",
    "EarLandmarks3D",
    "EarPoint",
    "NoVisibleEarError",
    "SagittalMirror",
    "backproject",
    "cast_rays",
    "crop_from_points",
    "detect_ear_landmarks",
    "ear_landmarks",
    "ear_landmarks_from_geometry",
    "ear_names",
    "ensure_ear_landmarks",
    "find_ear_model",
    "head_frame",
    "head_yaw_deg",
    "ict_ear_landmarks",
    "lift_ear_landmarks",
    "points_visible",
    "sagittal_mirror",
    "with_ear_landmarks",
]
