"""Dense face landmarks: MediaPipe's 468-point face mesh on onnxruntime.

Kartynnik et al., "Real-time Facial Surface Geometry from Monocular Video on Mobile GPUs",
CVPR Workshops 2019; with ``LandmarkerConfig(model="attention")`` MediaPipe's
``face_landmark_with_attention`` (Grishchenko et al., "Attention Mesh: High-fidelity Face
Mesh Prediction in Real-time", CVPR Workshops 2020), whose lip and eye points are refined
by sub-networks on attention crops and which adds 10 iris points; its 468 points replace
the mesh's at the same indices (MediaPipe's ``LandmarksRefinementCalculator``: x and y
refined, z kept), so the order is the face mesh's.

From a detection, the region of interest is MediaPipe's
(``face_detection_front_detection_to_roi.pbtxt``): the detection box, rotated so that the
line between the eye keypoints is horizontal, made square on its longer side and scaled by
1.5; it is warped into the 192×192 input (values in [0, 1], edge pixels replicated), and
the network's points are projected back into the image (``LandmarkProjectionCalculator``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..errors import FileFormatError, InvalidInputError
from .crop import RotatedRect, crop_to_tensor
from .detector import FaceDetection
from .image import as_rgb

__all__ = ["FaceLandmarks", "LandmarkerConfig", "FaceLandmarker", "roi_from_detection"]

N_MESH_POINTS = 468


@dataclass(frozen=True, kw_only=True)
class LandmarkerConfig:
    """Options of the face mesh stage (defaults: MediaPipe's).

    Attributes:
        roi_scale: the square region is this many times the detection box's longer side.
        min_presence: faces whose face-presence probability is below this are dropped by
            :func:`headrecon.landmarks2d.landmarks`.
        input_size: the network's square input, px.
        threads: onnxruntime intra-op threads (0: onnxruntime's default).
        model: ``"mesh"`` (``face_landmark``, MediaPipe's ``refine_landmarks=False``) or
            ``"attention"`` (``face_landmark_with_attention``, ``refine_landmarks=True``).
    """

    roi_scale: float = 1.5
    min_presence: float = 0.5
    input_size: int = 192
    threads: int = 0
    model: str = "mesh"

    def __post_init__(self) -> None:
        if self.model not in ("mesh", "attention"):
            raise InvalidInputError(f"LandmarkerConfig.model: expected 'mesh' or "
                                    f"'attention', got {self.model!r}")


@dataclass(frozen=True, eq=False)
class FaceLandmarks:
    """Landmarks of one face, image pixels.

    Attributes:
        points: (468, 3) float64: x, y in image px; z is relative depth in the same px
            scale (MediaPipe's: smaller is nearer the camera, roughly zero at the face
            centre).
        ibug68: (68, 2) float64 px: the iBUG-68 equivalents (see :mod:`.maps`).
        box: (4,) float64 the detection box ``(x_min, y_min, x_max, y_max)``, px.
        score: detector confidence in [0, 1].
        presence: the mesh network's face-presence probability in [0, 1].
        roi: the rotated square fed to the mesh network.
        iris: (10, 2) float64 px with ``model="attention"`` (None with the plain mesh):
            MediaPipe's points 468–477; 468–472 (centre first) are the iris of the eye at
            mesh points 33/133 (the subject's right eye, on the image's left in a frontal
            photo), 473–477 the other one.
    """

    points: np.ndarray
    ibug68: np.ndarray
    box: np.ndarray
    score: float
    presence: float
    roi: RotatedRect
    iris: np.ndarray | None = None


def _normalize_radians(a: float) -> float:
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def roi_from_detection(det: FaceDetection, image_size: tuple[int, int],
                       scale: float = 1.5) -> RotatedRect:
    """MediaPipe's face-mesh region for a detection.

    ``DetectionsToRectsCalculator`` (box centre; rotation ``0 - atan2(-(y1 - y0), x1 - x0)``
    from the right-eye (0) to the left-eye (1) keypoint) then ``RectTransformationCalculator``
    (``square_long``, ``scale_x = scale_y = scale``).
    """
    x0, y0 = det.keypoints[0]
    x1, y1 = det.keypoints[1]
    rotation = _normalize_radians(0.0 - math.atan2(-(y1 - y0), x1 - x0))
    b = det.box
    cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
    side = max(b[2] - b[0], b[3] - b[1]) * scale
    return RotatedRect((float(cx), float(cy)), (float(side), float(side)), float(rotation))


class FaceLandmarker:
    """The 468-point face mesh network (plain or with attention) on a detection's region."""

    def __init__(self, model_path: str | os.PathLike[str] | None = None, *,
                 config: LandmarkerConfig | None = None,
                 cache: str | os.PathLike[str] | None = None) -> None:
        from .convert import find_landmark_models

        self.config = config or LandmarkerConfig()
        if model_path is None:
            found = find_landmark_models(cache)
            model_path = (found.landmarker_attention if self.config.model == "attention"
                          else found.landmarker)
        self.model_path = os.fspath(model_path)
        self._refinement: dict[str, np.ndarray] | None = None

    def preprocess(self, image: np.ndarray, roi: RotatedRect) -> np.ndarray:
        """(1, 192, 192, 3) float32 in [0, 1]: ``roi`` of an (H, W, 3) uint8 RGB image."""
        n = self.config.input_size
        return crop_to_tensor(image, roi, (n, n), (0.0, 1.0), border="replicate")

    def _outputs(self, tensor: np.ndarray) -> dict[str, np.ndarray]:
        from ._onnx import session

        sess = session(self.model_path, self.config.threads)
        name = sess.get_inputs()[0].name
        outs = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {name: tensor}),
                        strict=True))
        if self.config.model == "attention" and self._refinement is None:
            import json

            meta = sess.get_modelmeta().custom_metadata_map.get("headrecon.refinement")
            if meta is None:
                raise FileFormatError(self.model_path, "expected the attention model's "
                                                       "refinement map (run `headrecon "
                                                       "setup-landmarks --force`)")
            self._refinement = {k: np.asarray(v, np.int64) for k, v in json.loads(meta).items()}
        return outs

    def run_network(self, tensor: np.ndarray) -> tuple[np.ndarray, float]:
        """(468, 3) points in input-tensor px and the face-presence probability (with the
        attention model: the refined points; its irises are in :meth:`run_attention`)."""
        points, _, presence = self.run_attention(tensor)
        return points, presence

    def run_attention(self, tensor: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, float]:
        """(468, 3) points and (10, 2) iris points (None for the plain mesh), input-tensor px,
        and the face-presence probability."""
        outs = self._outputs(tensor)
        vals = list(outs.values())
        mesh = next(o for o in vals if o.size == 3 * N_MESH_POINTS)
        flag = next(o for o in vals if o.size == 1)
        points = mesh.reshape(N_MESH_POINTS, 3).astype(np.float64)
        iris = None
        if self.config.model == "attention":
            assert self._refinement is not None
            for out_name, idx in self._refinement.items():
                points[idx, :2] = outs[out_name].reshape(-1, 2)
            iris = np.concatenate([outs["output_left_iris"].reshape(5, 2),
                                   outs["output_right_iris"].reshape(5, 2)]).astype(np.float64)
        logit = float(np.clip(flag.reshape(()), -100, 100))
        return points, iris, 1.0 / (1.0 + math.exp(-logit))

    def __call__(self, image: np.ndarray, detection: FaceDetection) -> FaceLandmarks:
        """Landmarks of the face of ``detection`` in ``image`` (uint8, RGB channel order)."""
        from .maps import mesh_to_ibug68

        image = as_rgb(image)
        n = self.config.input_size
        roi = roi_from_detection(detection, image.shape[:2], self.config.roi_scale)
        raw, iris_t, presence = self.run_attention(self.preprocess(image, roi))
        xy = roi.to_image(raw[:, :2], (n, n))
        z = raw[:, 2] / n * roi.size[0]
        points = np.concatenate([xy, z[:, None]], axis=1)
        ibug = mesh_to_ibug68(points[:, :2])
        iris = None if iris_t is None else roi.to_image(iris_t, (n, n))
        for a in (points, ibug, iris):
            if a is not None:
                a.setflags(write=False)
        return FaceLandmarks(points, ibug, detection.box, detection.score, presence, roi, iris)
