"""Ear landmarks from an image and a fitted head: 2D detection, then lifting to 3D (paper Sec. 5).

**Detection** (:func:`detect_ear_landmarks`). The fitted head says where its ears are: its
20 ear landmarks per side, projected with the fitted camera, place a first crop of each ear
(:func:`headrecon.ears.crop.crop_from_points`). An ear is *visible* when at least
``min_visible`` of its landmarks are visible under the fitted camera (ray casting on the
fitted mesh, :func:`headrecon.ears.geometry.points_visible`); only visible ears are run
through the network. **Refinement (the detector step)**: the network's points re-place the
crop (same rule: centre and size from the predicted ear) and the network runs again
(``refine_iterations`` times, default 1), which corrects a misplaced initial crop — the
network is trained on crops jittered by ±15 % of their side, ×0.8–1.3 in size and ±12°.

**Lifting** (:func:`lift_ear_landmarks`), for each detected ear:

1. *Back-projection*: the ray through each visible detected point meets the fitted mesh
   (its depth under that pixel), giving 3D points in the model frame.
2. *Rigid correction*: ``solve_pnp`` between the fitted mesh's 3D ear landmarks and the 2D
   detections (visible points, started from the fitted camera) gives a camera pose that
   explains the ear best; the ear's rigid correction in the model frame is
   ``T = cam_fit^-1 ∘ cam_pnp`` and the lifted ear is ``T`` applied to the fitted ear
   landmarks. It is applied only when the fitted ear misses the detections by more than
   the detector's error (RMS >= ``min_misfit_px``; otherwise PnP would fit detection
   noise), and a correction beyond ``max_correction_deg`` / ``max_correction_mm`` is
   rejected (the ear stays where the fit put it); ``correction_ok`` says which.
3. *Depth lift* (``lift="depth"``, the default): each visible detected point is placed
   on the ray through its pixel at the camera-frame depth of the corrected ear landmark
   (the fitted mesh's depth there), so the lifted ear reprojects exactly onto the
   detections; the ear's points that are not visible move by the mean of those moves.
   (A ray cast onto the fitted mesh — ``backprojected`` — can hit the cheek or hair
   region of a misplaced fitted ear, so depth comes from the ear's own landmarks.)
   ``lift="rigid"`` keeps the rigidly corrected ear.
4. *Mirroring*: the head's sagittal mirror is estimated from the fitted mesh's
   left/right landmark pairs (iBUG-68 and the ear points; Procrustes of the points with
   their mirror image, :func:`headrecon.ears.geometry.sagittal_mirror`). An ear that is
   not visible is replaced by the mirror image of the visible ear's lifted points.

The visible ear is the one with more visible landmarks; the head yaw seen from the camera
(``yaw_deg``, positive = the subject's right side towards the camera,
``docs/conventions.md``) is reported as a check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validate import as_array
from ..camera import Camera, matrix_to_axis_angle, solve_pnp, transform_points
from ..errors import HeadreconError, InvalidInputError, ShapeMismatchError
from ..landmarks import IBUG68
from .crop import EarCrop, crop_from_points
from .definitions import EAR_SIDES, N_EAR_POINTS, ear_names, head_frame
from .geometry import IBUG68_MIRROR, SagittalMirror, backproject, points_visible, sagittal_mirror

__all__ = [
    "EarConfig",
    "EarLandmarks2D",
    "EarLandmarks3D",
    "NoVisibleEarError",
    "detect_ear_landmarks",
    "lift_ear_landmarks",
    "ear_landmarks",
    "head_yaw_deg",
]


class NoVisibleEarError(HeadreconError):
    """Neither ear is visible under the fitted camera (nothing to lift or mirror)."""


@dataclass(frozen=True, kw_only=True)
class EarConfig:
    """Settings of detection and lifting (see the module docstring)."""

    min_visible: int = 6
    visibility_tol_mm: float = 1.5
    refine_iterations: int = 1
    max_correction_deg: float = 25.0
    max_correction_mm: float = 15.0
    # the fitted ear is corrected only when it misses the detections by more than the
    # detector's own error (RMS px; the packaged network's is ~3 px on 80 px ears):
    # below that, PnP would fit detection noise
    min_misfit_px: float = 4.0
    # "rigid": the (PnP-corrected) fitted ear; "depth": then each visible detected point
    # is moved onto its pixel's ray at the camera depth of that (corrected) ear landmark,
    # the ear's other points by the mean of those moves (see the module docstring)
    lift: str = "depth"
    # the 2D ear network (a spec for headrecon.ears.find_ear_model): "default" (fine-tuned
    # on the FRL London training people), "synthetic" (synthetic renders only), a cache
    # name or an .onnx path; used when no landmarker is passed
    network: str = "default"


@dataclass(frozen=True, eq=False)
class EarLandmarks2D:
    """2D ear landmarks of one image.

    Attributes:
        names: (2, 20) landmark names, left ear then right ear (subject's sides).
        points: (2, 20, 2) detected pixels (NaN for an ear that was not detected).
        initial: (2, 20, 2) the fitted head's ear landmarks projected (the crop prior).
        visible: (2, 20) bool, the fitted ear landmark is visible under the fitted camera.
        detected: (2,) bool, the ear was run through the network.
        crops: the final crop of each ear (``None`` if not detected).
        visible_ear: ``"left"``, ``"right"`` or ``None`` (neither visible).
        yaw_deg: head yaw seen from the camera (positive shows the subject's right ear).
    """

    names: tuple[tuple[str, ...], tuple[str, ...]]
    points: np.ndarray
    initial: np.ndarray
    visible: np.ndarray
    detected: np.ndarray
    crops: tuple[EarCrop | None, EarCrop | None]
    visible_ear: str | None
    yaw_deg: float

    def to_dict(self) -> dict:
        return {
            "visible_ear": self.visible_ear,
            "yaw_deg": self.yaw_deg,
            "ears": {
                side: {
                    "names": list(self.names[k]),
                    "points_px": self.points[k].tolist(),
                    "initial_px": self.initial[k].tolist(),
                    "visible": self.visible[k].tolist(),
                    "detected": bool(self.detected[k]),
                }
                for k, side in enumerate(EAR_SIDES)
            },
        }


@dataclass(frozen=True, eq=False)
class EarLandmarks3D:
    """3D ear landmarks in the model frame (mm).

    Attributes:
        names: (2, 20), left then right.
        points: (2, 20, 3) the result: lifted (rigidly corrected) for a visible ear,
            mirrored for the other.
        backprojected: (2, 20, 3) ray hits of the detections on the fitted mesh (NaN where
            the point was not visible or not detected).
        fitted: (2, 20, 3) the fitted mesh's ear landmarks.
        correction_R, correction_t: (2, 3, 3), (2, 3) rigid correction per ear (identity
            where none was applied).
        correction_ok: (2,) bool, the PnP correction was applied.
        mirrored: (2,) bool, the ear was replaced by the mirror of the other.
        visible_ear: ``"left"`` or ``"right"``.
        reprojection_rmse_px: (2,) of the lifted ear against the detections (NaN if not
            detected).
        mirror: the head's sagittal mirror.
    """

    names: tuple[tuple[str, ...], tuple[str, ...]]
    points: np.ndarray
    backprojected: np.ndarray
    fitted: np.ndarray
    correction_R: np.ndarray
    correction_t: np.ndarray
    correction_ok: np.ndarray
    mirrored: np.ndarray
    visible_ear: str
    reprojection_rmse_px: np.ndarray
    mirror: SagittalMirror

    def to_dict(self) -> dict:
        return {
            "visible_ear": self.visible_ear,
            "sagittal_plane": {"normal": self.mirror.normal.tolist(),
                               "offset_mm": self.mirror.offset,
                               "residual_mm": self.mirror.residual_mm},
            "ears": {
                side: {
                    "names": list(self.names[k]),
                    "points_mm": self.points[k].tolist(),
                    "backprojected_mm": [[None if not np.isfinite(x) else float(x)
                                          for x in row] for row in self.backprojected[k]],
                    "mirrored": bool(self.mirrored[k]),
                    "correction_applied": bool(self.correction_ok[k]),
                    "correction_rotation_deg": float(np.degrees(np.linalg.norm(
                        matrix_to_axis_angle(self.correction_R[k])))),
                    "correction_translation_mm": self.correction_t[k].tolist(),
                    "reprojection_rmse_px": float(self.reprojection_rmse_px[k]),
                }
                for k, side in enumerate(EAR_SIDES)
            },
        }


# ------------------------------------------------------------------------------ inputs
def _model_of(layer):
    """A :class:`~headrecon.model.Model` from a Model or a MorphableModel."""
    model = getattr(layer, "model", layer)
    if not hasattr(model, "landmarks") or not hasattr(model, "shape"):
        raise InvalidInputError(
            f"layer: expected a headrecon Model or MorphableModel, got {type(layer).__name__}")
    return model


def _camera_and_vertices(fit, vertices) -> tuple[Camera, np.ndarray]:
    if isinstance(fit, Camera):
        cam = fit
        if vertices is None:
            raise InvalidInputError("vertices: expected the fitted vertices with a Camera")
    else:
        cam = getattr(fit, "camera", None)
        if cam is None and getattr(fit, "cameras", None):
            # headrecon.fitting.FitResult: the first image of the batch
            cam = fit.cameras[0]
            if vertices is None and getattr(fit, "vertices", None) is not None:
                vertices = np.asarray(fit.vertices)[0]
        if not isinstance(cam, Camera):
            raise InvalidInputError(
                f"fit: expected a Camera or a fit result with .camera, got {type(fit).__name__}")
        if vertices is None:
            vertices = getattr(fit, "vertices", None)
            if vertices is None:
                raise InvalidInputError("fit: expected .vertices (the fitted mesh)")
    v = np.asarray(vertices, dtype=np.float64)
    if hasattr(vertices, "detach"):
        v = vertices.detach().cpu().double().numpy()
    if v.ndim == 3 and v.shape[0] == 1:
        v = v[0]
    return cam, as_array(v, "vertices", shape=(None, 3))


def _ear_sets(model):
    for side in EAR_SIDES:
        missing = [n for n in ear_names(side) if n not in model.landmarks]
        if missing:
            raise InvalidInputError(
                f"model: expected ear landmarks ear_{side}_01..{N_EAR_POINTS:02d}, missing "
                f"{missing[:3]} (ICT-FaceKit: add them with headrecon.ears.with_ear_landmarks)")
    return [model.landmarks.subset(ear_names(s)) for s in EAR_SIDES]


def _surface_faces(model) -> np.ndarray:
    """Faces of the outer surface (the ``skin`` region when the model has one)."""
    faces = model.shape.faces
    skin = model.regions.get("skin")
    if skin is None:
        return faces
    mask = np.zeros(model.shape.n_vertices, bool)
    mask[skin] = True
    return faces[mask[faces].all(1)]


def head_yaw_deg(camera: Camera, ibug68: np.ndarray) -> float:
    """Yaw of the head seen from ``camera`` (``docs/conventions.md``: positive = the head
    turned to the subject's left, its right ear towards the camera), from the head frame
    of the iBUG-68 points (model frame, mm)."""
    R, o = head_frame(ibug68)
    c = R @ (camera.center - o)
    return float(math.degrees(math.atan2(-c[0], c[2])))


# ------------------------------------------------------------------------------ detect
def detect_ear_landmarks(
    image: np.ndarray,
    fit,
    layer,
    *,
    vertices: np.ndarray | None = None,
    landmarker=None,
    config: EarConfig = EarConfig(),
) -> EarLandmarks2D:
    """2D ear landmarks of a fitted head (see the module docstring).

    Args:
        image: (H, W[, 3]) uint8 RGB (or grey), the image the head was fitted to.
        fit: the fit: an object with ``.camera`` (:class:`~headrecon.camera.Camera`) and
            ``.vertices`` ((V, 3) mm, model frame), or a Camera with ``vertices=`` given.
        layer: the fitted :class:`~headrecon.model.Model` (or its MorphableModel), whose
            template carries ``ear_left_01..20`` / ``ear_right_01..20``.
        landmarker: an :class:`~headrecon.ears.landmarker.EarLandmarker` (default: the
            network named by ``config.network``).

    Returns:
        :class:`EarLandmarks2D` (an image with no visible ear gives ``detected`` all
        False and ``visible_ear`` None).
    """
    from .landmarker import EarLandmarker

    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.dtype != np.uint8:
        raise InvalidInputError(f"image: expected (H, W[, 3]) uint8, got {img.shape} {img.dtype}")
    if config.lift not in ("rigid", "depth"):
        raise InvalidInputError(f"config.lift: expected 'rigid' or 'depth', got {config.lift!r}")
    model = _model_of(layer)
    cam, verts = _camera_and_vertices(fit, vertices)
    if len(verts) != model.shape.n_vertices:
        raise ShapeMismatchError(
            f"vertices: expected {model.shape.n_vertices} (the model's), got {len(verts)}")
    if img.shape[:2] != (cam.height, cam.width):
        raise ShapeMismatchError(
            f"image: expected {cam.height}x{cam.width} (the fitted camera's), "
            f"got {img.shape[0]}x{img.shape[1]}")
    sets = _ear_sets(model)
    faces = _surface_faces(model)
    ear3 = np.stack([s.positions(verts) for s in sets])
    init = np.stack([cam.project(e).pixels for e in ear3])
    vis = np.stack([points_visible(e, cam, verts, faces, config.visibility_tol_mm)
                    for e in ear3])
    counts = vis.sum(1)
    ibug = model.landmarks.subset(IBUG68).positions(verts) if all(
        n in model.landmarks for n in IBUG68) else None
    yaw = head_yaw_deg(cam, ibug) if ibug is not None else float("nan")
    detected = counts >= config.min_visible
    points = np.full((2, N_EAR_POINTS, 2), np.nan)
    crops: list[EarCrop | None] = [None, None]
    if detected.any():
        net = landmarker if landmarker is not None else EarLandmarker(config.network)
        for k, side in enumerate(EAR_SIDES):
            if not detected[k]:
                continue
            crop = crop_from_points(init[k], side)
            for it in range(1 + max(0, int(config.refine_iterations))):
                pred = crop.to_image(net(crop.warp(img)[None])[0])
                last = crop
                if it == config.refine_iterations:
                    break
                try:
                    crop = crop_from_points(pred, side)
                except InvalidInputError:
                    # a degenerate prediction (points collapsed): keep this crop's result
                    break
            points[k], crops[k] = pred, last
    if not detected.any():
        visible_ear = None
    elif counts[0] != counts[1]:
        visible_ear = EAR_SIDES[int(np.argmax(counts))]
    else:
        visible_ear = "right" if yaw > 0 else "left"
    return EarLandmarks2D(
        (ear_names("left"), ear_names("right")), points, init, vis, detected,
        (crops[0], crops[1]), visible_ear, yaw,
    )


# ------------------------------------------------------------------------------ lift
def _symmetric_pairs(model, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Landmark positions and their mirror partners: iBUG-68 (if defined) + both ears."""
    names: list[str] = []
    partner: list[int] = []
    if all(n in model.landmarks for n in IBUG68):
        names += list(IBUG68)
        partner += list(IBUG68_MIRROR)
    off = len(names)
    left, right = ear_names("left"), ear_names("right")
    names += list(left) + list(right)
    partner += [off + N_EAR_POINTS + i for i in range(N_EAR_POINTS)]
    partner += [off + i for i in range(N_EAR_POINTS)]
    return model.landmarks.subset(names).positions(verts), np.asarray(partner)


def lift_ear_landmarks(
    detections: EarLandmarks2D,
    fit,
    layer,
    *,
    vertices: np.ndarray | None = None,
    config: EarConfig = EarConfig(),
) -> EarLandmarks3D:
    """3D ear landmarks from 2D detections, the fitted camera and the fitted mesh.

    Args:
        detections: from :func:`detect_ear_landmarks` (or built with exact points).
        fit, layer, vertices: as for :func:`detect_ear_landmarks`.

    Raises:
        NoVisibleEarError: neither ear was detected.
    """
    model = _model_of(layer)
    cam, verts = _camera_and_vertices(fit, vertices)
    if len(verts) != model.shape.n_vertices:
        raise ShapeMismatchError(
            f"vertices: expected {model.shape.n_vertices} (the model's), got {len(verts)}")
    if detections.visible_ear is None or not np.any(detections.detected):
        raise NoVisibleEarError(
            "detections: no ear is visible under the fitted camera (need "
            f">= {config.min_visible} visible ear landmarks on one side)")
    sets = _ear_sets(model)
    faces = _surface_faces(model)
    fitted = np.stack([s.positions(verts) for s in sets])
    back = np.full((2, N_EAR_POINTS, 3), np.nan)
    lifted = fitted.copy()
    corr_R = np.repeat(np.eye(3)[None], 2, 0)
    corr_t = np.zeros((2, 3))
    ok = np.zeros(2, bool)
    rmse = np.full(2, np.nan)
    for k in range(2):
        if not detections.detected[k]:
            continue
        pts = np.asarray(detections.points[k], np.float64)
        use = detections.visible[k] & np.isfinite(pts).all(1)
        if use.any():
            back[k, use] = backproject(pts[use], cam, verts, faces)
        misfit = float(np.sqrt(((cam.project(fitted[k, use]).pixels - pts[use]) ** 2)
                               .sum(1).mean())) if use.any() else 0.0
        if use.sum() >= 4 and misfit >= config.min_misfit_px:
            pnp = solve_pnp(fitted[k, use], pts[use], cam.K, initial=cam)
            if pnp.success:
                # cam_pnp = cam ∘ T  ->  T = cam^-1 ∘ cam_pnp (model frame)
                R_T = cam.R.T @ pnp.R
                t_T = cam.R.T @ (pnp.t - cam.t)
                # report the correction about the ear's centre (rotation + shift of it)
                c = fitted[k].mean(0)
                shift = float(np.linalg.norm(R_T @ c + t_T - c))
                ang = float(np.degrees(np.linalg.norm(matrix_to_axis_angle(R_T))))
                if ang <= config.max_correction_deg and shift <= config.max_correction_mm:
                    corr_R[k], corr_t[k], ok[k] = R_T, t_T, True
                    lifted[k] = transform_points(fitted[k], R_T, t_T)
        if config.lift == "depth" and use.any():
            lifted[k] = _depth_lift(lifted[k], pts, use, cam)
        proj = cam.project(lifted[k]).pixels
        good = np.isfinite(pts).all(1)
        if good.any():
            rmse[k] = float(np.sqrt(((proj[good] - pts[good]) ** 2).sum(1).mean()))
    p_all, partner = _symmetric_pairs(model, verts)
    mirror = sagittal_mirror(p_all, partner)
    vis_k = EAR_SIDES.index(detections.visible_ear)
    mirrored = ~np.asarray(detections.detected, bool)
    out = lifted.copy()
    for k in range(2):
        if mirrored[k]:
            # ear_<other>_NN mirrored is ear_<k>_NN: the same numbering on both sides
            out[k] = mirror.apply(lifted[vis_k])
    return EarLandmarks3D(
        detections.names, out, back, fitted, corr_R, corr_t, ok, mirrored,
        detections.visible_ear, rmse, mirror,
    )


def _depth_lift(ear: np.ndarray, pixels: np.ndarray, use: np.ndarray, cam: Camera
                ) -> np.ndarray:
    """``ear`` (20, 3) with the ``use`` points moved onto the rays of ``pixels`` at their
    own camera depth, and the others by the mean move."""
    z = cam.to_camera_frame(ear[use])[:, 2]
    world = cam.unproject(pixels[use], z)
    out = ear.copy()
    moves = world - ear[use]
    out[~use] += moves.mean(0)
    out[use] = world
    return out


def ear_landmarks(image, fit, layer, *, vertices=None, landmarker=None,
                  config: EarConfig = EarConfig()) -> tuple[EarLandmarks2D, EarLandmarks3D]:
    """:func:`detect_ear_landmarks` then :func:`lift_ear_landmarks`."""
    det = detect_ear_landmarks(image, fit, layer, vertices=vertices, landmarker=landmarker,
                               config=config)
    return det, lift_ear_landmarks(det, fit, layer, vertices=vertices, config=config)
