"""Automatic 3D landmarks on a raw scan: render it, detect in 2D, back-project, fuse.

The approach of LSFM (Booth et al., "A 3D Morphable Model learnt from 10,000 faces", CVPR
2016, Sec. 3.1, and "Large Scale 3D Morphable Models", IJCV 2018, Sec. 4.1): a scan has
no landmarks, but renders of it are images a 2D landmark detector works on, and the depth
buffer of each render turns every 2D landmark back into a point on the scan's surface.

:func:`scan_landmarks` does, for a scan in any pose and scale (mm):

1. **Frontal search.** The scan is rendered from ``n_directions`` directions spread
   evenly over the sphere (a Fibonacci lattice, after the six axis directions) around its
   bounding-box centre; each render is tried at the four quarter-turn rotations of the
   image (so any roll is within 45° of one), and the face detector's best score picks the
   view (the search stops early at a score of ``accept_score``). The 468-point face
   mesh (:mod:`headrecon.landmarks2d`) on that view, back-projected through the depth
   buffer, is similarity-aligned to MediaPipe's canonical face mesh (Umeyama 1991, with
   trimming), which gives the face's up and forward directions, its centre and its scale.
   This is repeated once from the frontal view it found. No detection, or a face mesh that
   the canonical face does not fit (``max_alignment_rms``), gives ``detected=False``.
2. **Face views.** The face is rendered at the ``views`` (yaw, pitch) around the found
   frame (:meth:`headrecon.camera.Camera.orbit`); in each the detector + face mesh give
   468 points, each back-projected through the depth buffer (:func:`backproject_depth`)
   to a 3D point on the scan.
3. **Fusion** (per point, :func:`fuse_observations`): the geometric median of the views'
   3D points; views in which that estimate is self-occluded (the depth buffer holds a
   surface more than ``occlusion_tol_mm`` in front of it, or its surface normal faces
   away) are dropped; then the views within ``inlier_mm`` of the median of the rest are
   kept (RANSAC-style consensus around a robust start) and averaged; the result is
   snapped to the scan surface. ``spread_mm`` is the RMS distance of the kept views'
   points to the result, ``n_views`` their number.
4. **Names.** iBUG-68 points ``ibug01..ibug68`` are the means of their face-mesh points
   (``headrecon/data/mediapipe_to_ibug68.toml``, :func:`headrecon.landmarks2d.maps.
   mesh_to_ibug68_indices`). The detector places some of them differently from a model's
   anatomical landmarks (the nose ridge, the jaw contour, the eye corners by a few mm);
   given ``model``, its dense map (:func:`headrecon.fitting.dense.dense_map_for`: the
   refined one where it is committed or cached) says where the detector's points lie on
   the model mean, and the offset from those to the model's own landmark is carried onto
   the scan through the similarity between the map's points on the mean and the fused
   face-mesh points, then snapped to the surface.
5. **Ears** (``ears=True``): the template ear landmarks of ``model`` (when it has none,
   or no model is given: the synthetic default head, whose 20 points per ear are the
   definitions of :mod:`headrecon.ears.definitions`) are placed on the scan by that similarity as a
   prior; each ear is rendered from the side (``ear_yaws_deg`` around a pure side view);
   the prior's projection places the ear crop, the ear network
   (:class:`headrecon.ears.EarLandmarker`) predicts the 20 points, the crop is re-placed
   from its prediction and the network runs again; the points are back-projected and
   fused as in step 3. An ear whose prior is not on the scan (too far from the surface)
   is skipped.

Untextured scans (``colors=None``) are rendered light grey with the same lighting; the
detector then sees only shading (docs/landmarks.md has the detection rate both ways).

Frames and units: the scan's own frame, mm; cameras in the OpenCV convention of
:mod:`headrecon.camera`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from .._validate import as_array, check_faces
from ..camera import Camera, distance_to_fit
from ..errors import InvalidInputError, NonFiniteError, ShapeMismatchError
from ..landmarks import IBUG68
from ..mesh import Mesh, face_normals
from ..registration import SurfaceIndex, geometric_median, trimmed_procrustes

__all__ = [
    "ScanLandmarkConfig",
    "ScanLandmarks",
    "ScanView",
    "backproject_depth",
    "fuse_observations",
    "scan_landmarks",
    "sphere_directions",
]

log = logging.getLogger(__name__)

N_MESH = 468


@dataclass(frozen=True, kw_only=True)
class ScanLandmarkConfig:
    """Settings of :func:`scan_landmarks` (see the module docstring).

    Attributes:
        size: side of the square face and ear renders, px.
        coarse_size: side of the frontal-search renders, px.
        focal_px: focal length of every render, px (at ``size``; scaled for coarse ones).
        n_directions: view directions of the frontal search (Fibonacci sphere), tried
            after the six axis directions of the scan's frame (scanners mostly give a
            face along one of them).
        accept_score: the search stops at the first direction whose detection scores at
            least this (the frame is refined from there, step 1); None: try them all
            and keep the best.
        face_fill: the canonical face's bounding sphere spans this share of the image.
        views: (yaw, pitch) pairs in degrees of the face views, around the found frontal
            frame (signs of :meth:`headrecon.camera.Camera.orbit`: +yaw shows the
            subject's right side, +pitch the top of the head).
        ears: detect ear landmarks on side views.
        ear_yaws_deg: yaws of each ear's views away from the pure side view (90°).
        ear_pitches_deg: pitches of the ear views.
        ear_fill: the ear prior's bounding sphere spans this share of the image.
        ear_network: the ear network (a spec for :func:`headrecon.ears.find_ear_model`).
        ear_max_prior_mm: a fused ear point farther than this from its prior (the model's
            ear landmark placed by the face similarity), in model mm (times the fitted
            scale), is dropped: on synthetic raw scans an ear view now and then
            back-projects a point onto the far side of the head or a shoulder, 140-160 mm
            off, while the good points lie within ~15 mm of the prior.
        contour_max_yaw_deg: the face-oval points (the jaw contour and forehead outline,
            ``DENSE_GROUPS["face_oval"]``) are taken only from the face views with
            ``|yaw|`` up to this: the detector puts them on the occluding contour, which
            moves over the surface as the head turns, so views at other yaws see a
            different surface point under the same name. None (default): all views;
            measured on the synthetic default (``benchmarks/scan_landmarks.py
            --contour-max-yaw 10``), frontal-only contour points were worse with the
            dense-map correction, whose face-oval convention was calibrated on renders at
            yaws within ±30°.
        occlusion_tol_mm: a view sees a fused point when its depth buffer is within this
            of the point's depth (and the point's normal faces the camera).
        inlier_mm: views whose 3D point is farther than this from the robust estimate
            are outliers.
        max_alignment_rms: largest RMS residual, in canonical-face mm (MediaPipe's
            canonical face is ~150 mm tall), of the face mesh's back-projected points to the
            aligned canonical face; above it the "face" is rejected.
        min_face_views: fewer face views with a face than this give ``detected=False``.
        supersample: anti-aliasing factor of the face and ear renders.
        detector_threads: onnxruntime threads of the networks (0: its default).
    """

    size: int = 480
    coarse_size: int = 256
    focal_px: float = 900.0
    n_directions: int = 26
    accept_score: float | None = 0.8
    face_fill: float = 0.6
    views: tuple[tuple[float, float], ...] = (
        (0.0, 0.0), (-20.0, 0.0), (20.0, 0.0), (-35.0, 0.0), (35.0, 0.0),
        (0.0, -15.0), (0.0, 15.0), (-20.0, 10.0), (20.0, 10.0),
    )
    ears: bool = True
    ear_yaws_deg: tuple[float, ...] = (-15.0, 0.0, 15.0)
    ear_pitches_deg: tuple[float, ...] = (0.0,)
    ear_fill: float = 0.75
    ear_network: str = "default"
    ear_max_prior_mm: float = 30.0
    contour_max_yaw_deg: float | None = None
    occlusion_tol_mm: float = 3.0
    inlier_mm: float = 5.0
    max_alignment_rms: float = 15.0
    min_face_views: int = 2
    supersample: int = 1
    detector_threads: int = 1

    def __post_init__(self) -> None:
        for name in ("size", "coarse_size", "n_directions", "min_face_views"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise InvalidInputError(f"ScanLandmarkConfig.{name}: expected an integer "
                                        f">= 1, got {v}")
        for name in ("focal_px", "occlusion_tol_mm", "inlier_mm", "max_alignment_rms",
                     "ear_max_prior_mm"):
            if not getattr(self, name) > 0:
                raise InvalidInputError(f"ScanLandmarkConfig.{name}: expected > 0, got "
                                        f"{getattr(self, name)}")
        for name in ("face_fill", "ear_fill"):
            if not 0 < getattr(self, name) <= 1:
                raise InvalidInputError(f"ScanLandmarkConfig.{name}: expected in (0, 1], got "
                                        f"{getattr(self, name)}")
        views = tuple((float(a), float(b)) for a, b in self.views)
        if not views:
            raise InvalidInputError("ScanLandmarkConfig.views: expected at least one view")
        object.__setattr__(self, "views", views)
        object.__setattr__(self, "ear_yaws_deg", tuple(float(x) for x in self.ear_yaws_deg))
        object.__setattr__(self, "ear_pitches_deg",
                           tuple(float(x) for x in self.ear_pitches_deg))


@dataclass(frozen=True, eq=False)
class ScanView:
    """One render used for the landmarks.

    Attributes:
        camera: the camera (OpenCV convention, scan frame).
        kind: ``"face"``, ``"ear_left"`` or ``"ear_right"``.
        found: the detector (face) or the ear prior (ear) gave points in this view.
        score: detector score (face views; NaN for ears).
        camera_yaw, camera_pitch: the view's yaw and pitch, degrees, around the face's
            frontal frame (ear views: yaw about ±90).
    """

    camera: Camera
    kind: str
    found: bool
    score: float = float("nan")
    camera_yaw: float = float("nan")
    camera_pitch: float = float("nan")


@dataclass(frozen=True, eq=False)
class ScanLandmarks:
    """Landmarks found on one scan.

    Attributes:
        points: name -> (3,) float64, mm, scan frame, on the scan surface.
        spread_mm: name -> RMS distance of the agreeing views' points to the result, mm.
        n_views: name -> number of views that agreed on the point.
        detected: whether a face was found.
        reason: why not (empty when ``detected``).
        frontal: (3,) unit vector, the face's forward direction in the scan frame (NaN
            when not detected).
        up: (3,) unit vector, the face's up direction (NaN when not detected).
        scale: size of the face relative to MediaPipe's canonical face (NaN if none).
        alignment_rms: RMS residual of the canonical face fit, canonical mm.
        views: the renders used.
        convention: ``"detector"`` (the face-mesh means of the MediaPipe->iBUG table) or
            ``"model:<name> (<dense map source>)"`` (corrected to that model's landmarks).
    """

    points: dict[str, np.ndarray]
    spread_mm: dict[str, float]
    n_views: dict[str, int]
    detected: bool
    reason: str = ""
    frontal: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    up: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    scale: float = float("nan")
    alignment_rms: float = float("nan")
    views: tuple[ScanView, ...] = ()
    convention: str = "detector"

    def to_json_dict(self) -> dict[str, list[float]]:
        """``{name: [x, y, z]}`` (mm), the format ``headrecon register --landmarks`` reads."""
        return {k: [float(x) for x in v] for k, v in self.points.items()}

    @property
    def frontal_camera(self) -> Camera | None:
        """The first face view's camera (the frontal one with the default views)."""
        return next((v.camera for v in self.views if v.kind == "face"), None)


# ----------------------------------------------------------------------------- helpers
def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    if int(n) != n or n < 1:
        raise InvalidInputError(f"n: expected an integer >= 1, got {n}")
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, 1.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), z, r * np.sin(phi)], axis=1)


def backproject_depth(camera: Camera, depth_mm: np.ndarray, pixels: np.ndarray,
                      *, max_step_mm: float = 2.0, window: int = 4,
                      jump_mm: float = 10.0) -> np.ndarray:
    """3D points on the rendered surface under ``pixels``.

    The depth is interpolated bilinearly from the four pixel centres around each pixel
    position when all four are covered and agree within ``max_step_mm`` (a smooth
    surface); otherwise (a silhouette or a depth step) the front-most covered pixel of
    the 3×3 around it is used. When a surface more than ``jump_mm`` nearer lies within
    ``window`` px, that front-most surface is taken instead: the detector puts outline
    points (the jaw contour) on the visible outline of the face, up to a few pixels off,
    and they belong to its near side, not to the neck or shoulder behind it. Pixels with
    nothing rendered around them, or outside the image, give NaN.

    Args:
        camera: the render's camera. depth_mm: (H, W) camera-frame z, 0 where empty.
        pixels: (N, 2) px (NaN rows allowed).

    Returns:
        (N, 3) float64 scan-frame points, mm (NaN where none).
    """
    d = np.asarray(depth_mm, dtype=np.float64)
    h, w = camera.height, camera.width
    if d.shape != (h, w):
        raise ShapeMismatchError(f"depth_mm: expected shape ({h}, {w}), got {d.shape}")
    px = as_array(pixels, "pixels", shape=(None, 2), finite=False)
    out = np.full((len(px), 3), np.nan)
    ok = np.isfinite(px).all(1) & camera.in_image(np.nan_to_num(px, nan=-10.0))
    if not ok.any():
        return out
    u, v = px[ok, 0], px[ok, 1]
    u0 = np.clip(np.floor(u).astype(np.int64), 0, max(w - 2, 0))
    v0 = np.clip(np.floor(v).astype(np.int64), 0, max(h - 2, 0))
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    q = np.stack([d[v0, u0], d[v0, u1], d[v1, u0], d[v1, u1]], 1)
    smooth = (q > 0).all(1) & (q.max(1) - q.min(1) <= max_step_mm)
    z = (1 - fv) * ((1 - fu) * q[:, 0] + fu * q[:, 1]) + fv * ((1 - fu) * q[:, 2] + fu * q[:, 3])
    iu, iv = np.rint(u).astype(np.int64), np.rint(v).astype(np.int64)

    def front(r: int) -> np.ndarray:
        zf = np.full(len(u), np.inf)
        for dv in range(-r, r + 1):
            for du in range(-r, r + 1):
                dz = d[np.clip(iv + dv, 0, h - 1), np.clip(iu + du, 0, w - 1)]
                zf = np.where(dz > 0, np.minimum(zf, dz), zf)
        return zf

    near = front(1)
    z = np.where(smooth, z, near)
    wide = front(window)
    z = np.where(np.isfinite(wide) & (wide < np.where(z > 0, z, np.inf) - jump_mm), wide, z)
    good = np.isfinite(z) & (z > 0)
    idx = np.flatnonzero(ok)[good]
    out[idx] = camera.unproject(px[idx], z[good])
    return out


def fuse_observations(obs: np.ndarray, visible: np.ndarray | None = None, *,
                      inlier_mm: float = 5.0) -> tuple[np.ndarray, float, int]:
    """Robust fusion of one point's views (step 3 of the module docstring).

    Args:
        obs: (N, 3) the views' 3D points, mm, NaN rows for views without one.
        visible: (N,) bool, views that see the point (None: all).
        inlier_mm: consensus radius around the geometric median, mm.

    Returns:
        (point (3,), spread_mm, n_views): NaNs and 0 when no view has the point.
    """
    x = np.asarray(obs, dtype=np.float64)
    ok = np.isfinite(x).all(1)
    if visible is not None:
        v = ok & np.asarray(visible, bool)
        if v.any():
            ok = v
    if not ok.any():
        return np.full(3, np.nan), float("nan"), 0
    x = x[ok]
    m = geometric_median(x, iterations=30, eps=1e-6, tol=1e-6)
    r = np.linalg.norm(x - m, axis=1)
    keep = r <= inlier_mm
    if keep.sum() == 0:
        keep = r <= r.min() + 1e-9
    p = x[keep].mean(0)
    spread = float(np.sqrt(((x[keep] - p) ** 2).sum(1).mean()))
    return p, spread, int(keep.sum())


def _rot90_points(points: np.ndarray, k: int, size: int) -> np.ndarray:
    """Pixels of ``np.rot90(image, k)`` (square ``size``) back in the unrotated image."""
    p = np.array(points, dtype=np.float64, copy=True)
    for _ in range(k % 4):
        # np.rot90(a)[i, j] = a[j, n-1-i]: rotated (u', v') came from (n-1-v', u')
        u, v = p[..., 0].copy(), p[..., 1].copy()
        p[..., 0], p[..., 1] = size - 1 - v, u
    return p


def _trimmed_similarity(src: np.ndarray, dst: np.ndarray, keep: float = 0.8,
                        rounds: int = 3):
    """Umeyama similarity ``dst ≈ T(src)`` refitted on the ``keep`` share of the points
    with the smallest residuals; returns (T, rms of the kept residuals, mask)."""
    n_ok = int((np.isfinite(src).all(1) & np.isfinite(dst).all(1)).sum())
    if n_ok < 4:
        raise InvalidInputError(f"points: expected >= 4 finite pairs, got {n_ok}")
    T, mask = trimmed_procrustes(src, dst, keep=keep, rounds=rounds)
    r = np.linalg.norm(T.apply(src[mask]) - dst[mask], axis=1)
    return T, float(np.sqrt((r ** 2).mean())), mask


class _Scan:
    """The scan to render: mesh, surface index, normals, framing."""

    def __init__(self, vertices, faces, colors) -> None:
        v = as_array(vertices, "vertices", shape=(None, 3), finite=False)
        if not np.isfinite(v).all():
            raise NonFiniteError(f"vertices: expected finite values, got "
                                 f"{int((~np.isfinite(v)).any(1).sum())} rows with NaN/inf")
        if len(v) < 3:
            raise InvalidInputError(f"vertices: expected at least 3, got {len(v)}")
        f = check_faces(faces, len(v))
        if len(f) == 0:
            raise InvalidInputError("faces: expected at least one triangle, got 0")
        c = None
        if colors is not None:
            carr = np.asarray(colors)
            if carr.shape != (len(v), 3):
                raise ShapeMismatchError(f"colors: expected shape ({len(v)}, 3), got "
                                         f"{carr.shape}")
            if carr.dtype != np.uint8:
                raise InvalidInputError(f"colors: expected uint8 (0-255), got {carr.dtype}")
            c = carr.astype(np.float64) / 255.0
        self.mesh = Mesh(v, f, colors=c)
        used = np.unique(f)
        pts = v[used]
        lo, hi = pts.min(0), pts.max(0)
        self.centre = (lo + hi) / 2
        self.radius = float(np.linalg.norm(pts - self.centre, axis=1).max())
        if not self.radius > 0:
            raise InvalidInputError("vertices: expected a mesh with some extent, got all "
                                    "vertices at one point")
        self._index = None
        self._normals = None

    def index(self):
        if self._index is None:
            self._index = SurfaceIndex(self.mesh.vertices, self.mesh.faces)
        return self._index

    def snap(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest surface points and their face normals (NaN rows stay NaN)."""
        out = np.full_like(points, np.nan)
        nrm = np.full_like(points, np.nan)
        ok = np.isfinite(points).all(1)
        if ok.any():
            cp = self.index().query(points[ok])
            out[ok] = cp.points
            if self._normals is None:
                self._normals = face_normals(self.mesh.vertices, self.mesh.faces)
            nrm[ok] = self._normals[cp.face_ids]
        return out, nrm


def _visible_in(views, points: np.ndarray, normals: np.ndarray, tol: float) -> np.ndarray:
    """(N_views, P) bool: each view's depth buffer shows the point (see
    :func:`headrecon.render.visible_points`)."""
    from .renderer import visible_points

    ok = np.isfinite(points).all(1)
    out = np.zeros((len(views), len(points)), bool)
    if not ok.any():
        return out
    for k, (cam, depth) in enumerate(views):
        out[k, ok] = visible_points(points[ok], normals[ok], cam, depth, tol)
    return out


def _fuse_all(obs: np.ndarray, views, scan: _Scan, cfg: ScanLandmarkConfig):
    """Fuse (N_views, P, 3) observations; returns (P, 3) points, (P,) spread, (P,) count."""
    n_pts = obs.shape[1]
    first = np.full((n_pts, 3), np.nan)
    for j in range(n_pts):
        first[j] = fuse_observations(obs[:, j], inlier_mm=cfg.inlier_mm)[0]
    first_s, nrm = scan.snap(first)
    vis = _visible_in(views, first_s, nrm, cfg.occlusion_tol_mm)
    pts = np.full((n_pts, 3), np.nan)
    spread = np.full(n_pts, np.nan)
    count = np.zeros(n_pts, np.int64)
    for j in range(n_pts):
        pts[j], spread[j], count[j] = fuse_observations(obs[:, j], vis[:, j],
                                                        inlier_mm=cfg.inlier_mm)
    snapped, _ = scan.snap(pts)
    return snapped, spread, count


# ----------------------------------------------------------------------------- model side
def _dense_map(model):
    """The model's dense map (:func:`headrecon.fitting.dense.dense_map_for`, found by the
    model's declared source id; ICT-FaceKit's ships for the import with and without the
    ear landmarks)."""
    from ..fitting.dense import dense_map_for

    # explicit, as before: a model without a refined map locates the scan's points through
    # the unrefined NICP map (a WARNING names `headrecon models dense-map`)
    return dense_map_for(model, allow_initial_map=True)


def _model_prior(model):
    """(dense map, its points on the mean (L, 3), model landmarks on the mean by name)."""
    mean = np.asarray(model.shape.mean, dtype=np.float64).reshape(-1, 3)
    dm = _dense_map(model)
    pos = dm.positions(mean)
    lms = {n: p for n, p in zip(model.landmarks.names, model.landmarks.positions(mean),
                                strict=True)}
    return dm, pos, lms


def _default_model():
    from ..io import resolve_model

    return resolve_model("synthetic-head")


# ----------------------------------------------------------------------------- main
def scan_landmarks(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
                   *, model=None, config: ScanLandmarkConfig = ScanLandmarkConfig(),
                   cache=None, progress=None) -> ScanLandmarks:
    """Landmarks of a raw scan (see the module docstring; LSFM, Booth et al. 2016/2018).

    Args:
        vertices: (V, 3) float, mm, any frame, pose and scale.
        faces: (F, 3) int, F >= 1.
        colors: (V, 3) uint8 sRGB per-vertex colours, or None (rendered light grey).
        model: a :class:`headrecon.Model` whose landmark convention the iBUG points are
            corrected to (through its dense map) and whose template ear landmarks place
            the ear crops; None: the detector's own iBUG convention, and the synthetic
            default head as the ear prior.
        config: :class:`ScanLandmarkConfig`.
        cache: where the converted face networks are (default: the cache directory).
        progress: optional ``progress(stage, done, total)`` callback (the CLI draws bars).

    Returns:
        :class:`ScanLandmarks`; a scan in which no view shows a face gives
        ``detected=False`` with the reason, never an exception.

    Raises:
        NonFiniteError, ShapeMismatchError, InvalidInputError: bad ``vertices``,
            ``faces`` or ``colors`` (the message names the input and the problem).
    """
    from ..fitting.dense import DENSE_GROUPS
    from ..landmarks2d import DetectorConfig, LandmarkerConfig
    from ..landmarks2d import detect_faces as _detect
    from ..landmarks2d import landmarks as _landmarks
    from ..landmarks2d.maps import canonical_face_mesh, mesh_to_ibug68_indices
    from .renderer import Renderer

    cfg = config
    if not isinstance(cfg, ScanLandmarkConfig):
        raise InvalidInputError(f"config: expected a ScanLandmarkConfig, got "
                                f"{type(cfg).__name__}")
    scan = _Scan(vertices, faces, colors)

    def tick(stage: str, done: int, total: int) -> None:
        if progress is not None:
            progress(stage, done, total)

    dcfg = DetectorConfig(threads=cfg.detector_threads)
    # MediaPipe's single pass: what the scan landmarks, the registration's failure
    # thresholds and docs/scans.md were measured with (the second and mirrored pass of the
    # default landmarker were not measured on scans)
    lcfg = LandmarkerConfig.single_pass(threads=cfg.detector_threads)
    canon = canonical_face_mesh().vertices
    canon_c = canon.mean(0)
    canon_r = float(np.linalg.norm(canon - canon_c, axis=1).max())

    def none(reason: str, views=(), **kw) -> ScanLandmarks:
        log.info("scan landmarks: %s", reason)
        return ScanLandmarks({}, {}, {}, False, reason, views=tuple(views), **kw)

    def face_points(img: np.ndarray, cam: Camera, depth, k: int = 0):
        """(468, 3) back-projected face-mesh points and the score, or (None, 0)."""
        im = np.ascontiguousarray(np.rot90(img, k)) if k else img
        faces_ = _landmarks(im, detector_config=dcfg, landmarker_config=lcfg, cache=cache)
        if not faces_:
            return None, 0.0
        f = faces_[0]
        px = _rot90_points(np.asarray(f.points)[:, :2], k, img.shape[0]) if k \
            else np.asarray(f.points)[:, :2]
        return backproject_depth(cam, depth, px), float(f.score)

    def align(p3: np.ndarray):
        T, rms, _ = _trimmed_similarity(canon, p3)
        return T, rms / T.scale

    # 1. frontal search -------------------------------------------------------------
    s = cfg.coarse_size
    f_coarse = cfg.focal_px * s / cfg.size
    dist = distance_to_fit(scan.radius, f_coarse, s, 0.95)
    dirs = np.concatenate([np.vstack([np.eye(3), -np.eye(3)])[[2, 5, 0, 3, 1, 4]],
                           sphere_directions(cfg.n_directions)])
    scored: list = []  # (score, order, camera, render, quarter turns)
    tried: set[int] = set()
    fits = {"no mesh": 0, "rms": []}

    def try_view(c) -> tuple | None:
        """The canonical-face frame from one candidate view, or None."""
        tried.add(c[1])
        p3, _ = face_points(c[3].color, c[2], c[3].depth_mm, c[4])
        if p3 is None or np.isfinite(p3).all(1).sum() < 100:
            fits["no mesh"] += 1
            return None
        T, rms = align(p3)
        fits["rms"].append(rms)
        return (T, rms) if rms <= cfg.max_alignment_rms else None

    frame = None
    with Renderer(s, s) as r:
        for i_dir, d in enumerate(dirs):
            tick("frontal search", i_dir, len(dirs))
            helper = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0, 0])
            cam = Camera.look_at(scan.centre + dist * d, scan.centre, helper, focal_px=f_coarse,
                                 width=s, height=s)
            res = r.render(scan.mesh, cam, cull_back_faces=False)
            here = []
            for k in range(4):
                det = _detect(np.ascontiguousarray(np.rot90(res.color, k)), config=dcfg,
                              cache=cache)
                if det.found:
                    here.append((float(det.faces[0].score), len(scored) + len(here), cam, res,
                                 k))
            scored += here
            if cfg.accept_score is not None and here:
                best = max(here, key=lambda x: x[0])
                if best[0] >= cfg.accept_score:
                    frame = try_view(best)
                    if frame is not None:
                        break
        tick("frontal search", len(dirs), len(dirs))
    if not scored:
        return none(f"no face found in {len(dirs)} directions x 4 rotations")
    if frame is None:
        for c in sorted(scored, key=lambda x: -x[0]):
            if c[1] in tried:
                continue
            if len(tried) >= 8:
                break
            frame = try_view(c)
            if frame is not None:
                break
    if frame is None:
        best_rms = f"{min(fits['rms']):.1f}" if fits["rms"] else "none"
        return none(f"no face: of {len(tried)} detections (best score "
                    f"{max(x[0] for x in scored):.2f}), {fits['no mesh']} had no face mesh "
                    f"and none fitted the canonical face within {cfg.max_alignment_rms} mm "
                    f"RMS (best {best_rms})")

    def frame_of(T):
        up = T.rotation[:, 1]
        fwd = T.rotation[:, 2]
        centre = T.apply(canon_c[None])[0]
        return up, fwd, centre, T.scale

    size = cfg.size
    face_dist = distance_to_fit(canon_r * frame[0].scale, cfg.focal_px, size, cfg.face_fill)
    views: list[ScanView] = []
    obs: list[np.ndarray] = []
    buffers: list[tuple[Camera, np.ndarray]] = []
    with Renderer(size, size, supersample=cfg.supersample) as r:
        # refine the frame once from its own frontal view
        up, fwd, centre, sc = frame_of(frame[0])
        cam = Camera.orbit(0.0, 0.0, face_dist, centre, cfg.focal_px, size, size, up=up,
                           forward=fwd)
        res = r.render(scan.mesh, cam, cull_back_faces=False)
        p3, _ = face_points(res.color, cam, res.depth_mm)
        if p3 is not None and np.isfinite(p3).all(1).sum() >= 100:
            T2, rms2 = align(p3)
            if rms2 <= cfg.max_alignment_rms:
                frame = (T2, rms2)
        up, fwd, centre, sc = frame_of(frame[0])
        face_dist = distance_to_fit(canon_r * sc, cfg.focal_px, size, cfg.face_fill)
        # 2. face views ---------------------------------------------------------------
        for i_view, (yaw, pitch) in enumerate(cfg.views):
            tick("face views", i_view, len(cfg.views))
            cam = Camera.orbit(yaw, pitch, face_dist, centre, cfg.focal_px, size, size, up=up,
                               forward=fwd)
            res = r.render(scan.mesh, cam, cull_back_faces=False)
            p3, score = face_points(res.color, cam, res.depth_mm)
            views.append(ScanView(cam, "face", p3 is not None, score, yaw, pitch))
            if p3 is not None:
                obs.append(p3)
                buffers.append((cam, np.asarray(res.depth_mm)))
        tick("face views", len(cfg.views), len(cfg.views))
        kw = dict(frontal=fwd, up=up, scale=sc, alignment_rms=frame[1])
        if len(obs) < cfg.min_face_views:
            return none(f"a face in {len(obs)} of {len(cfg.views)} face views (expected >= "
                        f"{cfg.min_face_views})", views, **kw)
        # 3. fusion -------------------------------------------------------------------
        stack = np.stack(obs)
        yaws = np.array([abs(v.camera_yaw) for v in views if v.found])
        oval = list(DENSE_GROUPS["face_oval"])
        if cfg.contour_max_yaw_deg is not None and (yaws <= cfg.contour_max_yaw_deg).any():
            stack[np.ix_(yaws > cfg.contour_max_yaw_deg, oval)] = np.nan
        dense, dense_spread, dense_n = _fuse_all(stack, buffers, scan, cfg)

        # 4. names --------------------------------------------------------------------
        table = mesh_to_ibug68_indices()
        points: dict[str, np.ndarray] = {}
        spread: dict[str, float] = {}
        count: dict[str, int] = {}
        convention = "detector"
        offsets = np.zeros((68, 3))

        def placed(mdl):
            """(dense map, its points on the mean, landmarks on the mean, scan_from_mean
            similarity or None)."""
            dm, dpos, lms = _model_prior(mdl)
            ok = np.isfinite(dense[dm.point_ids]).all(1)
            T = (_trimmed_similarity(dpos[ok], dense[dm.point_ids][ok])[0]
                 if ok.sum() >= 20 else None)
            return dm, dpos, lms, T

        if model is not None:
            dm, dpos, lms, T_model = placed(model)
            if T_model is not None:
                where = {int(i): k for k, i in enumerate(dm.point_ids)}
                for j, name in enumerate(IBUG68):
                    ids = table[j]
                    if name in lms and all(i in where for i in ids):
                        det_eq = np.mean([dpos[where[i]] for i in ids], axis=0)
                        offsets[j] = T_model.scale * T_model.rotation @ (lms[name] - det_eq)
                convention = f"model:{model.info.name} ({dm.source})"
        ib = np.full((68, 3), np.nan)
        for j, ids in enumerate(table):
            pts = dense[list(ids)]
            if np.isfinite(pts).all():
                ib[j] = pts.mean(0) + offsets[j]
        ib_s, _ = scan.snap(ib)
        for j, name in enumerate(IBUG68):
            ids = list(table[j])
            if np.isfinite(ib_s[j]).all():
                points[name] = ib_s[j]
                spread[name] = float(np.nanmax(dense_spread[ids]))
                count[name] = int(np.min(dense_n[ids]))

        # 5. ears ---------------------------------------------------------------------
        if cfg.ears:
            ear_model = model
            if ear_model is None or not all(n in ear_model.landmarks
                                            for n in ("ear_left_01", "ear_right_01")):
                ear_model = _default_model()
            T_ear = placed(ear_model)[3]
            if T_ear is not None:
                ear_views, ear_pts, ear_spread, ear_n = _ears(r, scan, ear_model, T_ear, up,
                                                             fwd, cfg)
                views += ear_views
                points.update(ear_pts)
                spread.update(ear_spread)
                count.update(ear_n)
    return ScanLandmarks(points, spread, count, True, "", views=tuple(views),
                         convention=convention, **kw)


def _ears(r, scan: _Scan, model, T_model, up, fwd, cfg: ScanLandmarkConfig):
    """Ear points of both sides (step 5 of the module docstring)."""
    from ..ears import EarLandmarker, crop_from_points, ear_names

    mean = np.asarray(model.shape.mean, dtype=np.float64).reshape(-1, 3)
    net = EarLandmarker(cfg.ear_network, threads=cfg.detector_threads)
    views: list[ScanView] = []
    pts: dict[str, np.ndarray] = {}
    spread: dict[str, float] = {}
    count: dict[str, int] = {}
    size = cfg.size
    for side in ("left", "right"):
        names = ear_names(side)
        if any(n not in model.landmarks for n in names):
            log.info("scan landmarks: the prior model lacks %s ear landmarks", side)
            continue
        prior = T_model.apply(model.landmarks.subset(names).positions(mean))
        snapped, _ = scan.snap(prior)
        miss = np.linalg.norm(snapped - prior, axis=1)
        if np.median(miss) > 15.0 * T_model.scale:
            log.info("scan landmarks: the %s ear prior is %.1f mm off the scan; skipped",
                     side, float(np.median(miss)))
            continue
        centre = prior.mean(0)
        radius = float(np.linalg.norm(prior - centre, axis=1).max())
        dist = distance_to_fit(max(radius, 1.0), cfg.focal_px, size, cfg.ear_fill)
        base = 90.0 if side == "right" else -90.0
        obs, buffers = [], []
        for dy in cfg.ear_yaws_deg:
            for pitch in cfg.ear_pitches_deg:
                yaw = base + (dy if side == "right" else -dy)
                cam = Camera.orbit(yaw, pitch, dist, centre, cfg.focal_px, size, size, up=up,
                                   forward=fwd)
                res = r.render(scan.mesh, cam, cull_back_faces=False)
                init = cam.project(prior).pixels
                try:
                    crop = crop_from_points(init, side)
                    pred = crop.to_image(net(crop.warp(res.color)[None])[0])
                    crop = crop_from_points(pred, side)
                    pred = crop.to_image(net(crop.warp(res.color)[None])[0])
                except InvalidInputError as exc:
                    log.info("scan landmarks: %s ear view at yaw %.0f: %s", side, yaw, exc)
                    views.append(ScanView(cam, f"ear_{side}", False, camera_yaw=yaw,
                                          camera_pitch=pitch))
                    continue
                views.append(ScanView(cam, f"ear_{side}", True, camera_yaw=yaw,
                                      camera_pitch=pitch))
                obs.append(backproject_depth(cam, res.depth_mm, pred))
                buffers.append((cam, np.asarray(res.depth_mm)))
        if not obs:
            continue
        p, sp, n = _fuse_all(np.stack(obs), buffers, scan, cfg)
        far = np.linalg.norm(p - prior, axis=1) > cfg.ear_max_prior_mm * T_model.scale
        if far.any():
            log.info("scan landmarks: %d %s ear points dropped (farther than %.0f mm from "
                     "the prior)", int(far.sum()), side, cfg.ear_max_prior_mm)
        for k, name in enumerate(names):
            if np.isfinite(p[k]).all() and not far[k]:
                pts[name], spread[name], count[name] = p[k], float(sp[k]), int(n[k])
    return views, pts, spread, count
