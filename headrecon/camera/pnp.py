"""Camera pose from 2D-3D correspondences (Perspective-n-Point), over OpenCV.

OpenCV is imported only inside :func:`solve_pnp`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validate import as_array
from ..errors import HeadreconError, InvalidInputError, NonFiniteError, ShapeMismatchError
from .conventions import Camera
from .pinhole import project_points
from .rotations import axis_angle_to_matrix, matrix_to_axis_angle

__all__ = ["PnPResult", "solve_pnp"]


@dataclass(frozen=True, eq=False)
class PnPResult:
    """The pose of a camera from 2D-3D correspondences.

    Attributes:
        R: (3, 3) cam_from_world rotation.
        t: (3,) cam_from_world translation, mm.
        rvec: (3,) the rotation as an axis-angle vector (radians), as OpenCV returns it.
        reprojection_rmse_px: RMS reprojection error over the inliers, pixels.
        inliers: (N,) bool, the correspondences used (all of them without RANSAC).
        success: whether OpenCV reported success.
    """

    R: np.ndarray
    t: np.ndarray
    rvec: np.ndarray
    reprojection_rmse_px: float
    inliers: np.ndarray
    success: bool

    def camera(self, K: np.ndarray, width: int, height: int) -> Camera:
        return Camera(K, self.R, self.t, width, height)


_PNP_METHODS = ("sqpnp", "iterative", "epnp", "ippe")


def solve_pnp(
    object_points: Any,
    image_points: Any,
    K: Any,
    *,
    initial: tuple[np.ndarray, np.ndarray] | Camera | None = None,
    method: str = "sqpnp",
    ransac: bool = False,
    ransac_threshold_px: float = 3.0,
    ransac_iterations: int = 200,
    refine: bool = True,
) -> PnPResult:
    """Camera pose from 3D points and their pixels, over ``cv2.solvePnP``.

    Args:
        object_points: (N, 3) world points, mm (N >= 4).
        image_points: (N, 2) pixels, OpenCV convention.
        K: (3, 3) intrinsics.
        initial: an initial pose ``(R, t)`` or a :class:`Camera`; with it the iterative
            (Levenberg-Marquardt) solver starts there instead of ``method``'s closed form.
        method: ``"sqpnp"`` (Terzakis & Lourakis 2020, globally optimal, default),
            ``"iterative"`` (DLT/homography initialisation + LM), ``"epnp"`` (Lepetit et
            al. 2009) or ``"ippe"`` (planar points).
        ransac: reject outliers with ``cv2.solvePnPRansac`` first.
        refine: polish the pose on the inliers with ``cv2.solvePnPRefineLM``.

    Returns:
        :class:`PnPResult`.
    """
    import cv2

    obj = as_array(object_points, "object_points", shape=(None, 3), finite=False)
    img = as_array(image_points, "image_points", shape=(None, 2), finite=False)
    Km = as_array(K, "K", shape=(3, 3))
    if len(obj) != len(img):
        raise ShapeMismatchError(
            f"object_points, image_points: expected the same number of points, "
            f"got {len(obj)} and {len(img)}"
        )
    if not np.isfinite(obj).all() or not np.isfinite(img).all():
        raise NonFiniteError(
            f"object_points/image_points: expected finite values, got "
            f"{int((~np.isfinite(obj)).any(1).sum())} / {int((~np.isfinite(img)).any(1).sum())} "
            "rows with NaN/inf (drop them before calling solve_pnp)"
        )
    if len(obj) < 4:
        raise InvalidInputError(f"solve_pnp: expected at least 4 points, got {len(obj)}")
    if method not in _PNP_METHODS:
        raise InvalidInputError(f"method: expected one of {_PNP_METHODS}, got {method!r}")
    flags = {
        "sqpnp": cv2.SOLVEPNP_SQPNP,
        "iterative": cv2.SOLVEPNP_ITERATIVE,
        "epnp": cv2.SOLVEPNP_EPNP,
        "ippe": cv2.SOLVEPNP_IPPE,
    }[method]
    obj64 = np.ascontiguousarray(obj, dtype=np.float64)
    img64 = np.ascontiguousarray(img, dtype=np.float64)
    dist = np.zeros(5)
    rvec0 = tvec0 = None
    if initial is not None:
        if isinstance(initial, Camera):
            R0, t0 = initial.R, initial.t
        else:
            R0 = as_array(initial[0], "initial R", shape=(3, 3))
            t0 = as_array(initial[1], "initial t", shape=(3,))
        rvec0 = np.asarray(matrix_to_axis_angle(R0), dtype=np.float64).reshape(3, 1)
        tvec0 = np.asarray(t0, dtype=np.float64).reshape(3, 1).copy()
        flags = cv2.SOLVEPNP_ITERATIVE
    inliers = np.ones(len(obj), dtype=bool)
    try:
        if ransac:
            ok, rvec, tvec, idx = cv2.solvePnPRansac(
                obj64, img64, Km, dist, rvec0, tvec0, useExtrinsicGuess=initial is not None,
                iterationsCount=int(ransac_iterations),
                reprojectionError=float(ransac_threshold_px),
                flags=flags,
            )
            inliers = np.zeros(len(obj), dtype=bool)
            if idx is not None:
                inliers[np.asarray(idx).ravel()] = True
        elif initial is not None:
            ok, rvec, tvec = cv2.solvePnP(obj64, img64, Km, dist, rvec0, tvec0,
                                          useExtrinsicGuess=True, flags=flags)
        else:
            ok, rvec, tvec = cv2.solvePnP(obj64, img64, Km, dist, flags=flags)
        ok = bool(ok) and rvec is not None
        if ok and refine and inliers.sum() >= 4:
            rvec, tvec = cv2.solvePnPRefineLM(
                obj64[inliers], img64[inliers], Km, dist, rvec.copy(), tvec.copy(),
                criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12),
            )
    except cv2.error as exc:
        raise HeadreconError(f"solve_pnp: OpenCV failed ({method}): {exc}") from exc
    if not ok:
        nan3 = np.full(3, np.nan)
        return PnPResult(np.full((3, 3), np.nan), nan3, nan3, float("nan"), inliers, False)
    rvec = np.asarray(rvec, dtype=np.float64).ravel()
    tvec = np.asarray(tvec, dtype=np.float64).ravel()
    R = np.asarray(axis_angle_to_matrix(rvec))
    proj = project_points(obj64[inliers], Km, R, tvec).pixels
    rmse = float(np.sqrt(((proj - img64[inliers]) ** 2).sum(1).mean())) if inliers.any() else 0.0
    return PnPResult(R, tvec, rvec, rmse, inliers, True)
