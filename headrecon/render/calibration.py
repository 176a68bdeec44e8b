"""Calibration renders for dense maps: model samples rendered and run through the detector.

:func:`calibration_iter` renders random heads of a model (identities N(0, I), a random
expression on a share of them, skin tones and lighting; eyebrows, eyes and lips painted at
the iBUG landmarks with :func:`headrecon.render.skin.face_feature_colors` so that the
detector sees a face), each at a yaw drawn uniformly in ``yaw_range_deg`` and a pitch drawn
from ``pitches_deg``, and runs headrecon's face detector + 468-point landmarker
(:func:`headrecon.landmarks2d.landmarks`) on every image. :func:`calibration_observations`
collects them as :class:`headrecon.fitting.dense.DenseObservations`, which
:func:`headrecon.fitting.dense.refine_dense_map` consumes.

Seeds: the default seed (1217; held-out renders use 1218) differs from the seed of the
benchmarks' test renders (``benchmarks/fit_renders.py --seed 0``) so that a map is not
fitted to the renders it is evaluated on; the identities are draws of the model itself,
not the benchmarks' held-out heads.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from ..camera import Camera, distance_to_fit
from ..errors import InvalidInputError
from ..landmarks import IBUG68, LandmarkSet
from ..landmarks2d.landmarker import LandmarkerConfig
from ..model import Model
from ..rng import make_generator, uniform

__all__ = ["CalibrationConfig", "CalibrationRender", "calibration_iter",
           "calibration_observations", "painting_landmarks"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class CalibrationConfig:
    """How to render calibration views.

    Attributes:
        n_renders: number of images (one head each).
        yaw_range_deg: yaws are uniform in this range, degrees (signs of
            :meth:`headrecon.camera.Camera.orbit`).
        pitches_deg: each image's pitch is one of these, uniformly.
        expression_share: share of heads given a random expression (1-3 blendshapes,
            weights U(0.3, 1)); needs a model with expressions.
        width, height: image size, px.
        focal_px: focal length, px.
        fill: the face region's bounding sphere fills this share of the image height.
        supersample: anti-aliasing factor of the renderer.
        framing_region: the region whose bounding sphere is framed (the whole mesh when
            the model has no such region).
        seed: seed of the ``torch.Generator`` behind every random choice.
        landmarker: the face-mesh settings of the detections
            (:class:`headrecon.landmarks2d.LandmarkerConfig`; its ``points_key`` is
            recorded in the observations and in a map refined on them).
    """

    n_renders: int = 60
    yaw_range_deg: tuple[float, float] = (-30.0, 30.0)
    pitches_deg: tuple[float, ...] = (-10.0, 0.0, 10.0)
    expression_share: float = 0.5
    width: int = 640
    height: int = 480
    focal_px: float = 960.0
    fill: float = 0.8
    supersample: int = 3
    framing_region: str = "face"
    seed: int = 1217
    landmarker: LandmarkerConfig = field(default_factory=LandmarkerConfig)

    def __post_init__(self) -> None:
        if self.n_renders < 1:
            raise InvalidInputError(f"n_renders: expected >= 1, got {self.n_renders}")
        lo, hi = self.yaw_range_deg
        if not lo <= hi:
            raise InvalidInputError(f"yaw_range_deg: expected (low, high), got {(lo, hi)}")
        if not self.pitches_deg:
            raise InvalidInputError("pitches_deg: expected at least one pitch")
        if not 0 <= self.expression_share <= 1:
            raise InvalidInputError(f"expression_share: expected in [0, 1], got "
                                    f"{self.expression_share}")


@dataclass(frozen=True, eq=False)
class CalibrationRender:
    """One calibration image and what the detector found on it.

    Attributes:
        vertices: (V, 3) the rendered head, mm, model frame.
        camera: the camera (OpenCV convention).
        points: (468, 2) detected face-mesh points, px; NaN when no face was found.
        yaw_deg, pitch_deg: the pose.
        expression: blendshape name -> weight.
        image: (H, W, 3) uint8 the render.
        detector: :attr:`headrecon.landmarks2d.LandmarkerConfig.points_key` of ``points``.
        identity: (K,) the head's standard-normal identity coefficients.
        face: the detector's :class:`headrecon.landmarks2d.FaceLandmarks` (None: no face).
    """

    vertices: np.ndarray
    camera: Camera
    points: np.ndarray
    yaw_deg: float
    pitch_deg: float
    expression: dict
    image: np.ndarray
    detector: str = ""
    identity: np.ndarray | None = None
    face: object = None

    @property
    def found(self) -> bool:
        return bool(np.isfinite(self.points).all())


def painting_landmarks(model: Model, dense_map=None) -> LandmarkSet:
    """The iBUG-68 points used to paint the face features: the model's own, and where it
    lacks some (e.g. the Surrey Face Model's jaw), the dense map's face-mesh equivalents
    (the first mesh point of the MediaPipe -> iBUG table)."""
    from ..landmarks2d.maps import mesh_to_ibug68_indices

    have = model.landmarks
    missing = [n for n in IBUG68 if n not in have]
    if not missing:
        return have.subset(IBUG68)
    if dense_map is None:
        raise InvalidInputError(f"model {model.info.name!r}: lacks iBUG landmarks "
                                f"{missing[:4]}...; pass its dense map to paint the face")
    table = dict(zip(IBUG68, mesh_to_ibug68_indices(), strict=True))
    pos = {int(p): k for k, p in enumerate(dense_map.point_ids)}
    tri, w = [], []
    for n in IBUG68:
        if n in have:
            k = have.index(n)
            tri.append(have.triangles[k])
            w.append(have.weights[k])
            continue
        k = next((pos[i] for i in table[n] if i in pos), None)
        if k is None:
            raise InvalidInputError(f"{n}: neither a model landmark nor in the dense map")
        tri.append(dense_map.triangles[k])
        w.append(dense_map.weights[k])
    return LandmarkSet(IBUG68, np.array(tri), np.array(w))


def calibration_iter(model: Model, config: CalibrationConfig | None = None, *,
                     dense_map=None, cache=None) -> Iterator[CalibrationRender]:
    """Render ``config.n_renders`` heads of ``model`` and detect their face-mesh points.

    Args:
        model: the model (with expressions for ``expression_share > 0``).
        config: :class:`CalibrationConfig`.
        dense_map: used only to paint the face of a model lacking iBUG landmarks.
        cache: where the converted landmark networks are (default: the cache directory).
    """
    from ..landmarks2d import landmarks
    from .dataset import model_samples
    from .renderer import Lighting, Renderer
    from .skin import face_feature_colors

    cfg = config or CalibrationConfig()
    paint = painting_landmarks(model, dense_map)
    g = make_generator(cfg.seed)
    with_expr = model.expressions is not None and cfg.expression_share > 0
    region = model.regions.get(cfg.framing_region)
    ids = np.arange(model.n_vertices) if region is None else region
    with Renderer(cfg.width, cfg.height, supersample=cfg.supersample) as r:
        for _ in range(cfg.n_renders):
            u = uniform((3,), g)
            expr = "random" if with_expr and u[0] < cfg.expression_share else "none"
            s = model_samples(model, 1, expressions=expr, generator=g)[0]
            v = s.mesh.vertices
            mesh = s.mesh.with_colors(face_feature_colors(v, paint, s.mesh.colors))
            lo, hi = cfg.yaw_range_deg
            yaw = float(lo + (hi - lo) * u[1])
            pitch = float(cfg.pitches_deg[min(int(u[2] * len(cfg.pitches_deg)),
                                              len(cfg.pitches_deg) - 1)])
            fv = v[ids]
            centre = (fv.max(0) + fv.min(0)) / 2
            radius = float(np.linalg.norm(fv - centre, axis=1).max())
            dist = distance_to_fit(radius, cfg.focal_px, cfg.height, cfg.fill)
            cam = Camera.orbit(yaw, pitch, dist, centre, cfg.focal_px, cfg.width, cfg.height)
            img = r.render(mesh, cam, lighting=Lighting.random(g)).color
            faces = landmarks(img, landmarker_config=cfg.landmarker, cache=cache)
            pts = (np.asarray(faces[0].points)[:, :2] if faces
                   else np.full((468, 2), np.nan))
            yield CalibrationRender(v, cam, pts, yaw, pitch, dict(s.expression), img,
                                    cfg.landmarker.points_key, s.identity,
                                    faces[0] if faces else None)


def calibration_observations(renders) -> object:
    """:class:`headrecon.fitting.dense.DenseObservations` of a sequence of
    :class:`CalibrationRender` (renders without a face are kept, as NaN rows)."""
    from ..fitting.dense import DenseObservations

    renders = list(renders)
    if not renders:
        raise InvalidInputError("renders: expected at least one")
    keys = {x.detector for x in renders}
    if len(keys) > 1:
        raise InvalidInputError(f"renders: expected detections of one landmarker, got "
                                f"{sorted(keys)}")
    return DenseObservations(
        np.stack([x.vertices for x in renders]),
        np.stack([np.asarray(x.camera.K) for x in renders]),
        np.stack([np.asarray(x.camera.R) for x in renders]),
        np.stack([np.asarray(x.camera.t) for x in renders]),
        np.stack([x.points for x in renders]), keys.pop())
