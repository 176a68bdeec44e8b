"""Geometry for lifting ear landmarks: ray casting on the fitted mesh and the sagittal mirror.

* :func:`cast_rays` — first intersection of rays with a triangle mesh (Möller & Trumbore,
  "Fast, minimum storage ray-triangle intersection", JGT 1997), vectorised over triangles;
  this gives the fitted mesh's depth under a pixel without an OpenGL context (the ears
  package is core and does not import :mod:`headrecon.render`).
* :func:`points_visible` — a point is visible when the first hit of the ray from the camera
  centre towards it lies within ``tol_mm`` of the point.
* :func:`sagittal_mirror` — the improper isometry ``x -> M x + t`` that best maps a point
  set onto its left/right partners (Procrustes of the points with their mirror image:
  reflect by ``diag(-1, 1, 1)``, then Kabsch, Umeyama 1991 Eq. 39–42 without scale); for a
  symmetric head it is the reflection across the sagittal plane, whose unit normal and
  offset :class:`SagittalMirror` also reports.
* :data:`IBUG68_MIRROR` — the iBUG-68 left/right permutation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import as_array
from ..camera import Camera
from ..errors import InvalidInputError, ShapeMismatchError

__all__ = [
    "cast_rays",
    "points_visible",
    "backproject",
    "SagittalMirror",
    "sagittal_mirror",
    "IBUG68_MIRROR",
]

# 0-based partner of each iBUG-68 point under a left/right mirror (midline points map to
# themselves): jaw 1..17 reversed, brows 18..22 <-> 27..23, nose bridge 28..31 fixed,
# nostrils 32..36 reversed, eyes 37..42 <-> 46..43, 48, 47, mouth 49..55 reversed,
# 56..60 reversed, 61..65 reversed, 66..68 reversed.
IBUG68_MIRROR: tuple[int, ...] = tuple(
    list(range(16, -1, -1))
    + list(range(26, 16, -1))
    + [27, 28, 29, 30]
    + list(range(35, 30, -1))
    + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40]
    + list(range(54, 47, -1))
    + list(range(59, 54, -1))
    + list(range(64, 59, -1))
    + list(range(67, 64, -1))
)


_BARY_EPS = 1e-7


def cast_rays(
    origins: np.ndarray, directions: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
    *, chunk: int = 16,
) -> tuple[np.ndarray, np.ndarray]:
    """First hits of rays with a mesh (both sides of every triangle count).

    Args:
        origins: (R, 3) or (3,) ray origins. directions: (R, 3) (need not be unit).
        vertices: (V, 3). faces: (F, 3).

    Returns:
        ``(t, face)``: (R,) ray parameter of the first hit (``origin + t · direction``, t > 0;
        ``inf`` for no hit) and (R,) int64 face id (-1 for no hit).
    """
    d = as_array(directions, "directions", shape=(None, 3))
    o = np.broadcast_to(np.asarray(origins, np.float64), d.shape)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    p0, e1, e2 = v[f[:, 0]], v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]
    t_out = np.full(len(d), np.inf)
    f_out = np.full(len(d), -1, np.int64)
    eps = 1e-12
    for i in range(0, len(d), chunk):
        dd, oo = d[i:i + chunk, None, :], o[i:i + chunk, None, :]  # (r, 1, 3)
        pvec = np.cross(dd, e2[None])  # (r, F, 3)
        det = np.einsum("fk,rfk->rf", e1, pvec)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = oo - p0[None]
        u = np.einsum("rfk,rfk->rf", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None])
        w = np.einsum("rk,rfk->rf", dd[:, 0], qvec) * inv
        t = np.einsum("fk,rfk->rf", e2, qvec) * inv
        # a ray through a vertex or an edge must not slip between the triangles that
        # share it: accept barycentrics a hair outside [0, 1]
        hit = ok & (u >= -_BARY_EPS) & (w >= -_BARY_EPS) & (u + w <= 1 + _BARY_EPS) & (t > 1e-9)
        t = np.where(hit, t, np.inf)
        j = t.argmin(1)
        t_out[i:i + chunk] = t[np.arange(len(j)), j]
        f_out[i:i + chunk] = np.where(np.isfinite(t_out[i:i + chunk]), j, -1)
    return t_out, f_out


def _camera_rays(camera: Camera, pixels: np.ndarray, vertices: np.ndarray,
                 faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hits of the rays from the camera centre through ``pixels`` (N, 2).

    Only the faces whose projected bounding box contains the pixel are tested (faces with
    a vertex behind the camera are always tested). Returns ``(t, dirs)``: distance along
    the unit world directions ``dirs`` (N, 3), ``inf`` where the ray misses.
    """
    px = np.asarray(pixels, np.float64)
    # the point at depth 1 mm on each pixel's ray, minus the centre: R^T K^-1 (u, v, 1)
    dirs = camera.unproject(px, np.ones(len(px))) - camera.center
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    pv, z = camera.project(v)
    fp = pv[f]  # (F, 3, 2)
    lo, hi = fp.min(1) - 0.5, fp.max(1) + 0.5
    behind = (z[f] <= 0).any(1)
    t = np.full(len(px), np.inf)
    for i in range(len(px)):
        cand = np.flatnonzero(behind | ((lo[:, 0] <= px[i, 0]) & (hi[:, 0] >= px[i, 0])
                                        & (lo[:, 1] <= px[i, 1]) & (hi[:, 1] >= px[i, 1])))
        if len(cand):
            t[i] = cast_rays(camera.center, dirs[i:i + 1], v, f[cand])[0][0]
    return t, dirs


def points_visible(points: np.ndarray, camera: Camera, vertices: np.ndarray,
                   faces: np.ndarray, tol_mm: float = 1.5) -> np.ndarray:
    """(N,) bool: the point projects into the image in front of the camera, and the ray
    from the camera centre through it first meets the mesh within ``tol_mm`` of the
    point (a point on the mesh that nothing hides)."""
    p = as_array(points, "points", shape=(None, 3))
    pix, z = camera.project(p)
    ok = (z > 0) & camera.in_image(pix)
    dist = np.linalg.norm(p - camera.center, axis=1)
    t, _ = _camera_rays(camera, pix, vertices, faces)
    return ok & np.isfinite(t) & (t >= dist - tol_mm)


def backproject(pixels: np.ndarray, camera: Camera, vertices: np.ndarray,
                faces: np.ndarray) -> np.ndarray:
    """(N, 3) world points where the rays through ``pixels`` (N, 2) first meet the mesh
    (NaN rows where they miss): the fitted mesh's depth at those pixels."""
    px = as_array(pixels, "pixels", shape=(None, 2), finite=False)
    good = np.isfinite(px).all(1)
    out = np.full((len(px), 3), np.nan)
    if not good.any():
        return out
    t, dirs = _camera_rays(camera, px[good], vertices, faces)
    pts = camera.center + t[:, None] * dirs
    pts[~np.isfinite(t)] = np.nan
    out[good] = pts
    return out


@dataclass(frozen=True, eq=False)
class SagittalMirror:
    """An improper isometry ``x -> M x + t`` (det M = -1) standing for the head's mirror.

    Attributes:
        M: (3, 3). t: (3,) mm.
        normal: (3,) unit normal of the mirror plane (the eigenvector of ``M`` for -1).
        offset: plane offset, mm: the plane is ``normal · x = offset``.
        residual_mm: RMS distance between the mirrored points and their partners.
    """

    M: np.ndarray
    t: np.ndarray
    normal: np.ndarray
    offset: float
    residual_mm: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) mirrored points."""
        return np.asarray(points, np.float64) @ self.M.T + self.t


def sagittal_mirror(points: np.ndarray, partner: np.ndarray) -> SagittalMirror:
    """The mirror that best maps ``points[i]`` onto ``points[partner[i]]``.

    Args:
        points: (N, 3), N >= 4 not all on a plane-symmetric degenerate set.
        partner: (N,) int, a permutation that is its own inverse (left <-> right, midline
            points fixed).

    Returns:
        :class:`SagittalMirror`.
    """
    p = as_array(points, "points", shape=(None, 3))
    j = as_array(partner, "partner", shape=(len(p),), dtype=np.int64)
    if len(p) < 4:
        raise InvalidInputError(f"points: expected at least 4, got {len(p)}")
    if j.min() < 0 or j.max() >= len(p) or not np.array_equal(j[j], np.arange(len(p))):
        raise ShapeMismatchError("partner: expected an involution of range(N)")
    s = np.diag([-1.0, 1.0, 1.0])
    src = p @ s  # reflected copy (S symmetric)
    dst = p[j]
    ms, md = src.mean(0), dst.mean(0)
    h = (src - ms).T @ (dst - md)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T  # proper rotation, dst ≈ r src + t
    m = r @ s
    t = md - r @ ms
    w, vecs = np.linalg.eig(m)
    k = int(np.argmin(np.abs(w - (-1.0))))
    n = np.real(vecs[:, k])
    n /= np.linalg.norm(n)
    # points on the plane are fixed: x = M x + t with x = offset n -> offset = n·t / 2
    offset = float(n @ t) / 2.0
    res = float(np.sqrt((((p @ m.T + t) - dst) ** 2).sum(1).mean()))
    return SagittalMirror(m, t, n, offset, res)
