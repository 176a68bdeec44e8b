"""Face detection and dense face landmarks on photos, offline, with onnxruntime.

The networks are MediaPipe 0.10.21's BlazeFace short- and full-range detectors and the
468-point face mesh (Apache-2.0), converted once to ONNX by :func:`setup_landmark_models` (CLI:
``headrecon setup-landmarks``) into ``cache_dir()/landmarks``. MediaPipe itself is never
imported. See ``docs/landmarks.md``.

Example:
    >>> from headrecon.landmarks2d import load_image, landmarks    # doctest: +SKIP
    >>> faces = landmarks(load_image("photo.jpg"))                 # doctest: +SKIP
    >>> faces[0].points.shape, faces[0].ibug68.shape               # doctest: +SKIP
    ((468, 3), (68, 2))

Importing this package needs only numpy; onnxruntime, OpenCV and PIL are imported when
used.
"""

from __future__ import annotations

import os
from functools import cache as _memo

import numpy as np

from ._onnx import configure as configure_onnx
from ._onnx import providers_in_use as onnx_providers_in_use
from .convert import ConvertedModels, find_landmark_models, setup_landmark_models
from .crop import RotatedRect
from .detector import (
    DETECTOR_MODELS,
    KEYPOINT_NAMES,
    DetectionResult,
    DetectorConfig,
    DetectorModel,
    FaceDetection,
    FaceDetector,
)
from .image import as_rgb, load_image
from .landmarker import FaceLandmarker, FaceLandmarks, LandmarkerConfig
from .maps import mesh_to_ibug68

__all__ = [
    "ConvertedModels",
    "DETECTOR_MODELS",
    "DetectionResult",
    "DetectorConfig",
    "DetectorModel",
    "FaceDetection",
    "FaceDetector",
    "FaceLandmarker",
    "FaceLandmarks",
    "KEYPOINT_NAMES",
    "LandmarkerConfig",
    "RotatedRect",
    "as_rgb",
    "configure_onnx",
    "detect_faces",
    "find_landmark_models",
    "landmarks",
    "load_image",
    "mesh_to_ibug68",
    "onnx_providers_in_use",
    "setup_landmark_models",
]


@_memo
def _detector(cache_key: str | None, config: DetectorConfig) -> FaceDetector:
    return FaceDetector(config=config, cache=cache_key)


@_memo
def _landmarker(cache_key: str | None, config: LandmarkerConfig) -> FaceLandmarker:
    return FaceLandmarker(config=config, cache=cache_key)


def detect_faces(image: np.ndarray, *, config: DetectorConfig | None = None,
                 cache: str | os.PathLike[str] | None = None) -> DetectionResult:
    """All faces in ``image`` ((H, W[, 1|3|4]) uint8 RGB), largest first.

    No face gives ``DetectionResult(faces=())`` with ``found == False``.
    """
    key = None if cache is None else os.fspath(cache)
    return _detector(key, config or DetectorConfig())(image)


def landmarks(image: np.ndarray, *, detector_config: DetectorConfig | None = None,
              landmarker_config: LandmarkerConfig | None = None,
              cache: str | os.PathLike[str] | None = None) -> list[FaceLandmarks]:
    """Detection then the 468-point mesh for every face, largest first (``[]`` if none).

    Faces whose mesh presence probability is below ``landmarker_config.min_presence``
    are left out, as MediaPipe does. With ``DetectorConfig(model="auto")`` (the default)
    the full-range detector is tried when the short-range one yields no face that passes
    this check (none detected, or only detections the mesh rejects, as happens at ~75°
    yaw).
    """
    image = as_rgb(image)
    key = None if cache is None else os.fspath(cache)
    lcfg = landmarker_config or LandmarkerConfig()
    dcfg = detector_config or DetectorConfig()
    det = _detector(key, dcfg)
    mesh = _landmarker(key, lcfg)
    out: list[FaceLandmarks] = []
    for network in dcfg.networks:
        faces = [mesh(image, face) for face in det.detect(image, network)]
        out = [f for f in faces if f.presence >= lcfg.min_presence]
        if out:
            break
    return out
