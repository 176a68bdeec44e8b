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
That single pass is MediaPipe's static-image mode (``LandmarkerConfig(second_pass=False,
mirror=False)``). By default two more passes follow, both measured to bring the points
closer to the truth (docs/landmarks.md, "Second and mirrored pass"):

* ``second_pass``: the mesh again on the region its own points give
  (:func:`roi_from_points`, as MediaPipe's video mode tracks a face from the previous
  frame), which frames the face better than the detector's box;
* ``mirror``: the mesh on the mirror image of that crop, its points mirrored back and
  re-indexed (:func:`headrecon.landmarks2d.maps.mesh_mirror_indices`), averaged with the
  direct pass: the part of the network's error that is not mirror-symmetric cancels.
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

__all__ = ["FaceLandmarks", "LandmarkerConfig", "FaceLandmarker", "roi_from_detection",
           "roi_from_points", "SINGLE_PASS_KEY", "default_points_key", "points_key_of",
           "LANDMARKER_MODELS"]

N_MESH_POINTS = 468

#: The face mesh networks of :attr:`LandmarkerConfig.model`.
LANDMARKER_MODELS = ("mesh", "attention")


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
        second_pass: run the mesh again on the region of its first points
            (:func:`roi_from_points`).
        mirror: average with the mesh's points on the mirrored image.
        (``second_pass=False, mirror=False`` is MediaPipe's static-image mode, bit for bit.)
    """

    roi_scale: float = 1.5
    min_presence: float = 0.5
    input_size: int = 192
    threads: int = 0
    model: str = "mesh"
    second_pass: bool = True
    mirror: bool = True

    def __post_init__(self) -> None:
        if self.model not in LANDMARKER_MODELS:
            raise InvalidInputError(f"LandmarkerConfig.model: expected 'mesh' or "
                                    f"'attention', got {self.model!r}")

    @classmethod
    def single_pass(cls, **kw) -> LandmarkerConfig:
        """MediaPipe's static-image mode: ``second_pass=False, mirror=False`` (other fields
        as given)."""
        return cls(second_pass=False, mirror=False, **kw)

    @property
    def points_key(self) -> str:
        """What decides the points (not ``threads`` or ``min_presence``), e.g.
        ``"mesh+second-pass+mirror"``; ``"mesh"`` is MediaPipe's single pass. Dense maps
        record the key of the detections they were refined on
        (:attr:`headrecon.fitting.dense.DenseMap.detector`)."""
        parts = [self.model]
        if self.roi_scale != 1.5 or self.input_size != 192:
            parts.append(f"roi{self.roi_scale:g}-in{self.input_size}")
        if self.second_pass:
            parts.append("second-pass")
        if self.mirror:
            parts.append("mirror")
        return "+".join(parts)


#: :attr:`LandmarkerConfig.points_key` of MediaPipe's single pass of the plain mesh: what
#: dense maps and noise calibrations written before they recorded the key were measured on.
SINGLE_PASS_KEY = "mesh"


def default_points_key() -> str:
    """:attr:`LandmarkerConfig.points_key` of the default landmarker (what dense maps and
    noise calibrations are looked up for)."""
    return LandmarkerConfig().points_key


def points_key_of(config: LandmarkerConfig | None) -> str:
    """:attr:`LandmarkerConfig.points_key` of ``config`` (None: the default landmarker)."""
    return default_points_key() if config is None else config.points_key


@dataclass(frozen=True, eq=False)
class FaceLandmarks:
    """Landmarks of one face, image pixels.

    Attributes:
        points: (468, 3) float64: x, y in image px; z is relative depth in the same px
            scale (MediaPipe's: smaller is nearer the camera, roughly zero at the face
            centre); with ``mirror`` the mean of the direct and the mirrored pass.
        ibug68: (68, 2) float64 px: the iBUG-68 equivalents (see :mod:`.maps`).
        box: (4,) float64 the detection box ``(x_min, y_min, x_max, y_max)``, px.
        score: detector confidence in [0, 1].
        presence: the mesh network's face-presence probability in [0, 1] on the
            detection's region (the first pass; a second or mirrored pass refines the
            points only where its own presence reaches ``min_presence``).
        roi: the rotated square fed to the mesh network (of the last direct pass used).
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


def roi_from_points(points: np.ndarray, scale: float = 1.5) -> RotatedRect:
    """The face-mesh region around earlier mesh points ((468, 2) px), as MediaPipe's video
    mode derives it from the previous frame (``face_landmarks_to_roi``): rotated so that the
    line from point 33 to point 263 (the outer eye corners) is horizontal, the points'
    bounding box in that rotated frame, made square on its longer side and scaled by
    ``scale``. (MediaPipe takes the box axis-aligned in the image, larger for a tilted
    face.)"""
    p = np.asarray(points, dtype=np.float64)[:, :2]
    (x0, y0), (x1, y1) = p[33], p[263]
    rotation = _normalize_radians(0.0 - math.atan2(-(y1 - y0), x1 - x0))
    c, s = math.cos(rotation), math.sin(rotation)
    rot = np.array([[c, -s], [s, c]])  # face frame -> image
    q = p @ rot  # image -> face frame (row vectors)
    lo, hi = q.min(0), q.max(0)
    cx, cy = rot @ ((lo + hi) / 2)
    side = float(max(hi - lo)) * scale
    return RotatedRect((float(cx), float(cy)), (side, side), float(rotation))


def _unmirror(points: np.ndarray, iris: np.ndarray | None, width: int):
    """Points (and irises) the network found on a mirrored crop of ``width`` px, in the
    unmirrored crop and in the face mesh's order: x -> width - x (the crop's corners are at
    0 and ``width``, :func:`.crop.crop_to_tensor`), each point swapped with its mirror
    partner; the two irises swap
    (the outline points' order within an iris is matched to the direct pass by
    :func:`_match_iris`)."""
    from .maps import mesh_mirror_indices

    p = points[mesh_mirror_indices()].copy()
    p[:, 0] = width - p[:, 0]
    if iris is None:
        return p, None
    q = np.concatenate([iris[5:], iris[:5]]).copy()
    q[:, 0] = width - q[:, 0]
    return p, q


def _match_iris(direct: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """``mirrored`` (10, 2) with each eye's outline points (1-4 after the centre) re-ordered
    to the nearest of ``direct``'s."""
    out = mirrored.copy()
    for e in (0, 5):
        d = direct[e + 1:e + 5]
        m = mirrored[e + 1:e + 5]
        cost = np.linalg.norm(d[:, None] - m[None], axis=2)
        order = np.argmin(cost, axis=1)
        if len(set(order.tolist())) == 4:
            out[e + 1:e + 5] = m[order]
    return out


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

    def preprocess(self, image: np.ndarray, roi: RotatedRect, *,
                   mirror: bool = False) -> np.ndarray:
        """(1, 192, 192, 3) float32 in [0, 1]: ``roi`` of an (H, W, 3) uint8 RGB image
        (with ``mirror``: mirrored left-right, :func:`.crop.crop_to_tensor`)."""
        n = self.config.input_size
        return crop_to_tensor(image, roi, (n, n), (0.0, 1.0), border="replicate",
                              mirror=mirror)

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

    def _pass(self, image: np.ndarray, roi: RotatedRect, *, mirror: bool = False):
        """The network on ``roi`` (with ``mirror``: on the region mirrored left-right — the
        mirrored image's crop in the mirrored region, sampled from ``image`` — its points
        mirrored back by :func:`_unmirror`): (468, 3) points and (10, 2) irises (or None)
        in image px, and the face-presence probability."""
        n = self.config.input_size
        raw, iris_t, presence = self.run_attention(self.preprocess(image, roi, mirror=mirror))
        if mirror:
            raw, iris_t = _unmirror(raw, iris_t, n)
        xy = roi.to_image(raw[:, :2], (n, n))
        z = raw[:, 2] / n * roi.size[0]
        iris = None if iris_t is None else roi.to_image(iris_t, (n, n))
        return np.concatenate([xy, z[:, None]], axis=1), iris, presence

    def __call__(self, image: np.ndarray, detection: FaceDetection) -> FaceLandmarks:
        """Landmarks of the face of ``detection`` in ``image`` (uint8, RGB channel order)."""
        from .maps import mesh_to_ibug68

        image = as_rgb(image)
        cfg = self.config
        roi = roi_from_detection(detection, image.shape[:2], cfg.roi_scale)
        points, iris, presence = self._pass(image, roi)
        # The first pass decides whether there is a face (its presence is MediaPipe's);
        # a later pass only refines the points, and only where it is sure of the face
        # itself (at ~75 deg yaw a pass on the first points' region can lose it).
        if cfg.second_pass and presence >= cfg.min_presence:
            roi2 = roi_from_points(points, cfg.roi_scale)
            p2, i2, s2 = self._pass(image, roi2)
            if s2 >= cfg.min_presence:
                roi, points, iris = roi2, p2, i2
        if cfg.mirror and presence >= cfg.min_presence:
            m_points, m_iris, m_presence = self._pass(image, roi, mirror=True)
            if m_presence >= cfg.min_presence:
                points = (points + m_points) / 2
                if iris is not None and m_iris is not None:
                    iris = (iris + _match_iris(iris, m_iris)) / 2
        ibug = mesh_to_ibug68(points[:, :2])
        for a in (points, ibug, iris):
            if a is not None:
                a.setflags(write=False)
        return FaceLandmarks(points, ibug, detection.box, detection.score, presence, roi, iris)
