"""BlazeFace face detection (MediaPipe's short- and full-range models) on onnxruntime.

Bazarevsky et al., "BlazeFace: Sub-millisecond Neural Face Detection on Mobile GPUs",
CVPR Workshops 2019. The network regresses, for each SSD anchor (Liu et al., SSD, ECCV
2016), a box and six keypoints relative to the anchor, and a face score. Decoding and
suppression follow MediaPipe's ``SsdAnchorsCalculator``, ``TensorsToDetectionsCalculator``
and ``NonMaxSuppressionCalculator`` (weighted NMS, BlazeFace §3's "blending" tie
resolution) with the options of ``face_detection_short_range.pbtxt`` and
``face_detection_full_range.pbtxt``:

* short range: 128×128 input, strides (8, 16, 16, 16), two anchors per cell and layer
  (interpolated scale), 16·16·2 + 8·8·6 = 896 anchors; faces within ~2 m of a phone camera;
* full range (``face_detection_full_range_sparse``): 192×192 input, one stride-4 layer,
  one anchor per cell (``interpolated_scale_aspect_ratio: 0``), 48·48 = 2304 anchors.
  Trained for smaller, farther faces; in ``benchmarks/detection_yaw.py`` it also finds
  faces turned further from the camera (docs/landmarks.md has the table).

The whole image is letterboxed into the square input (aspect ratio kept, black borders),
so any image size works; faces smaller than about 1/10 of the image's longer side are
beyond the short-range model. ``DetectorConfig(model="auto")`` runs the short-range model
and, only when it finds nothing, the full-range one.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import FileFormatError, InvalidInputError
from .crop import RotatedRect, crop_to_tensor
from .image import as_rgb

__all__ = [
    "DETECTOR_MODELS",
    "DetectorModel",
    "FaceDetection",
    "DetectionResult",
    "DetectorConfig",
    "FaceDetector",
    "ssd_anchors",
    "decode_detections",
    "weighted_nms",
    "KEYPOINT_NAMES",
]

# BlazeFace keypoints; right/left are the subject's (the right eye is on the image's left).
KEYPOINT_NAMES = ("right_eye", "left_eye", "nose_tip", "mouth_center", "right_ear_tragion",
                  "left_ear_tragion")


@dataclass(frozen=True, kw_only=True)
class DetectorModel:
    """The fixed SSD layout of one BlazeFace network (MediaPipe's graph options).

    Attributes:
        name: ``"short"`` or ``"full"``.
        input_size: the network's square input, px.
        strides: SSD feature-map strides (layers with equal strides share a grid).
        anchors_per_layer: anchors each layer adds per cell (2 with MediaPipe's
            interpolated scale, 1 without).
        num_anchors: the network's anchor count (checked against the layout).
        min_score: MediaPipe's score threshold for this network (applied before NMS).
    """

    name: str
    input_size: int
    strides: tuple[int, ...]
    anchors_per_layer: int
    num_anchors: int
    min_score: float


DETECTOR_MODELS: dict[str, DetectorModel] = {
    "short": DetectorModel(name="short", input_size=128, strides=(8, 16, 16, 16),
                           anchors_per_layer=2, num_anchors=896, min_score=0.5),
    # MediaPipe's full-range graph keeps scores >= 0.6 (checked: with it, boxes agree with
    # mp.solutions.face_detection(model_selection=1) to 1 px; with 0.5 they do not).
    "full": DetectorModel(name="full", input_size=192, strides=(4,), anchors_per_layer=1,
                          num_anchors=2304, min_score=0.6),
}
_MODEL_CHOICES = ("short", "full", "auto")


@dataclass(frozen=True, kw_only=True)
class DetectorConfig:
    """Options of the detector (defaults: MediaPipe's).

    Attributes:
        model: ``"short"`` (BlazeFace short range, MediaPipe's face-mesh default),
            ``"full"`` (full range) or ``"auto"`` (short range; full range only when the
            short-range model finds no face).
        min_score: keep detections with sigmoid score ≥ this; None: MediaPipe's value for
            each network (0.5 short range, 0.6 full range).
        nms_iou: boxes overlapping the best one by IoU > this are blended into it.
        anchor_offset: anchor centre within its cell, in cells.
        score_clip: raw logits are clipped to ±this before the sigmoid.
        threads: onnxruntime intra-op threads (0: onnxruntime's default).
    """

    model: str = "auto"
    min_score: float | None = None
    nms_iou: float = 0.3
    anchor_offset: float = 0.5
    score_clip: float = 100.0
    threads: int = 0

    def __post_init__(self) -> None:
        if self.model not in _MODEL_CHOICES:
            raise InvalidInputError(f"DetectorConfig.model: expected one of "
                                    f"{', '.join(_MODEL_CHOICES)}, got {self.model!r}")
        if self.min_score is not None and not 0.0 <= self.min_score <= 1.0:
            raise InvalidInputError(f"DetectorConfig.min_score: expected a value in [0, 1], "
                                    f"got {self.min_score}")

    @property
    def networks(self) -> tuple[str, ...]:
        """The networks tried, in order (``"auto"``: short, then full)."""
        return ("short", "full") if self.model == "auto" else (self.model,)


@dataclass(frozen=True, eq=False)
class FaceDetection:
    """One detected face, image pixels.

    Attributes:
        box: (4,) float64 ``(x_min, y_min, x_max, y_max)``, px.
        keypoints: (6, 2) float64 px, in :data:`KEYPOINT_NAMES` order.
        score: detector confidence in [0, 1].
    """

    box: np.ndarray
    keypoints: np.ndarray
    score: float

    @property
    def area(self) -> float:
        return float(max(self.box[2] - self.box[0], 0) * max(self.box[3] - self.box[1], 0))


@dataclass(frozen=True, eq=False)
class DetectionResult:
    """All faces found in one image, largest box first; ``faces == ()`` when none.

    Attributes:
        faces: the detections.
        image_size: (H, W) of the image, px.
        config: the detector's options.
        network: the network whose detections these are (``"short"`` or ``"full"``; with
            ``model="auto"`` and no face, the last one tried).
    """

    faces: tuple[FaceDetection, ...]
    image_size: tuple[int, int]
    config: DetectorConfig = field(default_factory=DetectorConfig)
    network: str = "short"

    @property
    def found(self) -> bool:
        return len(self.faces) > 0

    def __len__(self) -> int:
        return len(self.faces)


def ssd_anchors(input_size: int = 128, strides: tuple[int, ...] = (8, 16, 16, 16),
                offset: float = 0.5, anchors_per_layer: int = 2) -> np.ndarray:
    """SSD anchor centres ``(A, 2)`` in [0, 1] (x, y), MediaPipe's ``SsdAnchorsCalculator``.

    With one aspect ratio (1.0) plus the interpolated scale and ``fixed_anchor_size``, each
    layer contributes two anchors per cell (``anchors_per_layer=2``; one without the
    interpolated scale, as in the full-range model); consecutive layers with the same
    stride share a grid, so the short-range model has 16·16·2 + 8·8·6 = 896 anchors and the
    full-range one (192 px, stride 4) 48·48 = 2304, ordered by row, then column, then
    anchor within the cell. Anchor width and height are 1.
    """
    out = []
    i = 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        per_cell = anchors_per_layer * (j - i)
        fm = math.ceil(input_size / strides[i])
        ys, xs = np.meshgrid(np.arange(fm), np.arange(fm), indexing="ij")
        centres = np.stack([(xs + offset) / fm, (ys + offset) / fm], axis=-1).reshape(-1, 2)
        out.append(np.repeat(centres, per_cell, axis=0))
        i = j
    return np.concatenate(out).astype(np.float64)


def decode_detections(raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray,
                      input_size: int, min_score: float, score_clip: float = 100.0):
    """Decode network outputs to boxes, keypoints and scores in [0, 1] tensor coordinates.

    Args:
        raw_boxes: (A, 16) float: x, y, w, h of the box then 6 (x, y) keypoints, each in
            input px relative to the anchor centre (x, y) or absolute (w, h).
        raw_scores: (A,) float logits.
        anchors: (A, 2) anchor centres in [0, 1].
    Returns:
        boxes (N, 4) x_min, y_min, x_max, y_max; keypoints (N, 6, 2); scores (N,), only for
        anchors scoring ≥ ``min_score``.
    """
    scores = 1.0 / (1.0 + np.exp(-np.clip(raw_scores.astype(np.float64), -score_clip,
                                          score_clip)))
    keep = scores >= min_score
    r = raw_boxes[keep].astype(np.float64) / input_size
    a = anchors[keep]
    cx, cy = r[:, 0] + a[:, 0], r[:, 1] + a[:, 1]
    w, h = r[:, 2], r[:, 3]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    kps = r[:, 4:16].reshape(-1, 6, 2) + a[:, None, :]
    return boxes, kps, scores[keep]


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    x0 = np.maximum(box[0], boxes[:, 0])
    y0 = np.maximum(box[1], boxes[:, 1])
    x1 = np.minimum(box[2], boxes[:, 2])
    y1 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray,
                 iou_threshold: float):
    """MediaPipe's weighted non-maximum suppression.

    Repeatedly takes the best-scoring remaining box, gathers every remaining box (itself
    included) whose IoU with it exceeds ``iou_threshold``, and replaces it by their
    score-weighted mean box and keypoints; the score stays the best one's.

    Returns boxes (M, 4), keypoints (M, K, 2), scores (M,) in decreasing score order.
    """
    order = np.argsort(-scores, kind="stable")
    remaining = list(order)
    out_b, out_k, out_s = [], [], []
    while remaining:
        idx = np.array(remaining)
        best = idx[0]
        sim = _iou(boxes[best], boxes[idx])
        cand = idx[sim > iou_threshold]
        if len(cand) == 0:  # a degenerate (zero-area) best box
            cand = np.array([best])
        w = scores[cand][:, None]
        out_b.append((boxes[cand] * w).sum(0) / w.sum())
        out_k.append((keypoints[cand] * w[:, :, None]).sum(0) / w.sum())
        out_s.append(scores[best])
        rest = [i for i, s in zip(idx, sim, strict=True) if not s > iou_threshold and i != best]
        remaining = rest
    k = keypoints.shape[1] if keypoints.ndim == 3 else 0
    if not out_b:
        return np.zeros((0, 4)), np.zeros((0, k, 2)), np.zeros(0)
    return np.array(out_b), np.array(out_k), np.array(out_s)


class FaceDetector:
    """BlazeFace detector: short range, full range, or short then full (``"auto"``).

    Example:
        >>> det = FaceDetector(config=DetectorConfig(model="auto"))   # doctest: +SKIP
        >>> result = det(load_image("photo.jpg"))                    # doctest: +SKIP
        >>> result.found, result.network, result.faces[0].box        # doctest: +SKIP
    """

    def __init__(self, model_path: str | os.PathLike[str] | None = None, *,
                 config: DetectorConfig | None = None,
                 cache: str | os.PathLike[str] | None = None) -> None:
        """``model_path`` overrides the ONNX file of the first network tried (only with
        ``model="short"`` or ``"full"``)."""
        from .convert import find_landmark_models

        self.config = config or DetectorConfig()
        nets = self.config.networks
        if model_path is not None and len(nets) > 1:
            raise InvalidInputError("FaceDetector: expected model='short' or 'full' with an "
                                    "explicit model_path, got model='auto'")
        paths: dict[str, str] = {}
        if model_path is not None:
            paths[nets[0]] = os.fspath(model_path)
        else:
            found = find_landmark_models(cache)
            by_name = {"short": found.detector, "full": found.detector_full}
            paths = {n: os.fspath(by_name[n]) for n in nets}
        self.model_paths = paths
        self._anchors = {n: ssd_anchors(DETECTOR_MODELS[n].input_size,
                                        DETECTOR_MODELS[n].strides, self.config.anchor_offset,
                                        DETECTOR_MODELS[n].anchors_per_layer) for n in nets}

    @property
    def model_path(self) -> str:
        """The ONNX file of the first network tried."""
        return self.model_paths[self.config.networks[0]]

    def _net(self, network: str | None) -> DetectorModel:
        name = self.config.networks[0] if network is None else network
        if name not in self.model_paths:
            raise InvalidInputError(f"network: expected one of {', '.join(self.model_paths)}, "
                                    f"got {name!r}")
        return DETECTOR_MODELS[name]

    def input_rect(self, image_size: tuple[int, int]) -> RotatedRect:
        """The letterboxing square (image px) that is resized into the network input."""
        h, w = image_size
        side = float(max(h, w))
        return RotatedRect((w / 2.0, h / 2.0), (side, side), 0.0)

    def preprocess(self, image: np.ndarray, network: str | None = None) -> np.ndarray:
        """(1, N, N, 3) float32 input in [-1, 1] (N = 128 short, 192 full) for an
        (H, W, 3) uint8 RGB image; ``network`` defaults to the first one tried."""
        n = self._net(network).input_size
        return crop_to_tensor(image, self.input_rect(image.shape[:2]), (n, n), (-1.0, 1.0),
                              border="zero")

    def run_network(self, tensor: np.ndarray,
                    network: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Raw outputs ``(A, 16)`` boxes and ``(A,)`` logits for one input tensor
        (A = 896 short, 2304 full)."""
        from ._onnx import session

        spec = self._net(network)
        sess = session(self.model_paths[spec.name], self.config.threads)
        name = sess.get_inputs()[0].name
        outs = sess.run(None, {name: tensor})
        boxes = next(o for o in outs if o.shape[-1] == 16)[0]
        logits = next(o for o in outs if o.shape[-1] == 1)[0, :, 0]
        if len(boxes) != spec.num_anchors or len(logits) != spec.num_anchors:
            raise FileFormatError(self.model_paths[spec.name],
                                  f"expected {spec.num_anchors} anchors ({spec.name} range), "
                                  f"got {len(boxes)}")
        return boxes, logits

    def detect(self, image: np.ndarray, network: str) -> tuple[FaceDetection, ...]:
        """The faces one network finds in an (H, W, 3) uint8 RGB image, largest first."""
        cfg = self.config
        spec = self._net(network)
        n = spec.input_size
        raw_boxes, raw_scores = self.run_network(self.preprocess(image, spec.name), spec.name)
        min_score = spec.min_score if cfg.min_score is None else cfg.min_score
        boxes, kps, scores = decode_detections(raw_boxes, raw_scores, self._anchors[spec.name],
                                               n, min_score, cfg.score_clip)
        boxes, kps, scores = weighted_nms(boxes, kps, scores, cfg.nms_iou)
        rect = self.input_rect(image.shape[:2])
        faces = []
        for b, k, s in zip(boxes, kps, scores, strict=True):
            corners = rect.to_image(b.reshape(2, 2) * n, (n, n))
            faces.append(FaceDetection(box=corners.reshape(4),
                                       keypoints=rect.to_image(k * n, (n, n)), score=float(s)))
        faces.sort(key=lambda f: -f.area)
        for f in faces:
            f.box.setflags(write=False)
            f.keypoints.setflags(write=False)
        return tuple(faces)

    def __call__(self, image: np.ndarray) -> DetectionResult:
        """Detect all faces in ``image`` ((H, W), (H, W, 1|3|4) uint8; RGB channel order).

        Returns a :class:`DetectionResult`, faces sorted by box area, largest first; no face
        is ``result.found == False``, not an error. With ``model="auto"`` the full-range
        network runs only when the short-range one finds nothing; ``result.network`` says
        which one the faces come from.
        """
        image = as_rgb(image)
        faces: tuple[FaceDetection, ...] = ()
        network = self.config.networks[0]
        for network in self.config.networks:
            faces = self.detect(image, network)
            if faces:
                break
        return DetectionResult(faces, (int(image.shape[0]), int(image.shape[1])), self.config,
                               network)
