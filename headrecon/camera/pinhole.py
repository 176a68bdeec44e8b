"""The pinhole camera as pure torch functions: intrinsics, projection, back-projection.

The one projection of headrecon (OpenCV convention, see :mod:`headrecon.camera`):
``X_cam = R X + t``, ``[u, v, 1]^T ~ K X_cam``, depth ``z_cam``. Every function broadcasts
over leading batch dimensions, is differentiable, and (except :func:`kornia_camera`)
accepts numpy arrays too (numpy in, float64 numpy out). kornia is imported only inside
:func:`kornia_camera`.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch

from ..errors import InvalidInputError, ShapeMismatchError
from ._dispatch import dispatch

__all__ = [
    "Projection",
    "transform_points",
    "project_points",
    "unproject_points",
    "intrinsics",
    "image_center",
    "kornia_camera",
    "distance_to_fit",
]

# Below this |z| (mm) a point is treated as lying on the camera plane in projection.
_Z_EPS = 1e-9


class Projection(NamedTuple):
    """Projected points.

    Attributes:
        pixels: (..., N, 2) ``(u, v)`` in pixels, OpenCV convention.
        depth: (..., N) camera-frame z, mm (negative behind the camera).
    """

    pixels: Any
    depth: Any


@dispatch
def transform_points(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``R @ p + t`` for points ``(..., N, 3)``, ``R (..., 3, 3)``, ``t (..., 3)``.

    With ``cam_from_world`` ``R, t`` this takes world points (mm) to the camera frame.
    """
    # p_cam[n, i] = sum_j R[i, j] p[n, j] + t[i], as (N, 3) @ R^T (matmul: several times
    # faster than the equivalent einsum on CPU)
    return torch.matmul(points, R.transpose(-1, -2)) + t[..., None, :]


def _check_krt(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> None:
    if K.shape[-2:] != (3, 3) or R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ShapeMismatchError(
            f"K, R, t: expected (..., 3, 3), (..., 3, 3), (..., 3), "
            f"got {tuple(K.shape)}, {tuple(R.shape)}, {tuple(t.shape)}"
        )


@dispatch
def project_points(
    points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> Projection:
    """Pinhole projection in the OpenCV convention (differentiable).

    Args:
        points: (..., N, 3) world points, mm.
        K: (..., 3, 3) intrinsics, pixels.
        R: (..., 3, 3) cam_from_world rotation.
        t: (..., 3) cam_from_world translation, mm.

    Returns:
        :class:`Projection` with ``pixels (..., N, 2)`` and ``depth (..., N)``. Points
        behind the camera get a (meaningless) mirrored projection; mask them with
        ``depth > 0``.

    Example:
        >>> import torch
        >>> K = torch.tensor([[1000., 0, 320], [0, 1000., 240], [0, 0, 1]])
        >>> p = project_points(torch.tensor([[10., 0, 1000]]), K, torch.eye(3), torch.zeros(3))
        >>> p.pixels
        tensor([[330., 240.]])
    """
    if points.shape[-1:] != (3,):
        raise ShapeMismatchError(f"points: expected shape (..., N, 3), got {tuple(points.shape)}")
    _check_krt(K, R, t)
    pc = transform_points(points, R, t)
    z = pc[..., 2]
    # NaN-safe: replace |z| < eps by ±eps *before* dividing (a torch.where after the
    # division would still back-propagate the inf/NaN of the unselected branch).
    z_safe = torch.where(z.abs() < _Z_EPS, torch.full_like(z, _Z_EPS), z)
    xy = pc[..., :2] / z_safe[..., None]
    uv1 = torch.cat([xy, torch.ones_like(xy[..., :1])], -1)
    pix = torch.matmul(uv1, K.transpose(-1, -2))[..., :2]
    return Projection(pix, z)


@dispatch
def unproject_points(
    pixels: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, R: torch.Tensor,
    t: torch.Tensor,
) -> torch.Tensor:
    """The inverse of :func:`project_points`: world points ``(..., N, 3)`` (mm) that project
    to ``pixels (..., N, 2)`` at camera depth ``depth (..., N)`` (mm).

    ``X_cam = z K⁻¹ [u, v, 1]ᵀ``, ``X = Rᵀ (X_cam - t)``. With ``depth = 1`` and ``t``
    subtracted out (``X - camera centre``) this gives the viewing ray through each pixel.
    """
    if pixels.shape[-1:] != (2,) or depth.shape != pixels.shape[:-1]:
        raise ShapeMismatchError(
            f"pixels, depth: expected (..., N, 2) and (..., N), got {tuple(pixels.shape)} "
            f"and {tuple(depth.shape)}"
        )
    _check_krt(K, R, t)
    uv1 = torch.cat([pixels, torch.ones_like(pixels[..., :1])], -1)
    x_cam = torch.matmul(uv1, torch.linalg.inv(K).transpose(-1, -2)) * depth[..., None]
    # R^T (x - t) row-wise is (x - t) @ R
    return torch.matmul(x_cam - t[..., None, :], R)


@dispatch
def intrinsics(focal: torch.Tensor, principal: torch.Tensor) -> torch.Tensor:
    """Intrinsics ``K (..., 3, 3)`` of square pixels without skew, differentiably.

    Args:
        focal: (...,) focal lengths, pixels.
        principal: (..., 2) principal points ``(cx, cy)``, pixels (OpenCV convention; the
            image centre is :func:`image_center`).
    """
    if principal.shape[-1:] != (2,) or principal.shape[:-1] != focal.shape:
        raise ShapeMismatchError(
            f"focal, principal: expected (...,) and (..., 2), got {tuple(focal.shape)} and "
            f"{tuple(principal.shape)}"
        )
    z, o = torch.zeros_like(focal), torch.ones_like(focal)
    return torch.stack([
        torch.stack([focal, z, principal[..., 0]], -1),
        torch.stack([z, focal, principal[..., 1]], -1),
        torch.stack([z, z, o], -1)], -2)


@dispatch
def image_center(sizes: torch.Tensor) -> torch.Tensor:
    """Principal points ``(..., 2)`` at the centre of images of ``sizes (..., 2)``
    ``(width, height)``: ``((W - 1) / 2, (H - 1) / 2)``, since pixel ``(0, 0)`` is the
    centre of the top-left pixel."""
    if sizes.shape[-1:] != (2,):
        raise ShapeMismatchError(f"sizes: expected shape (..., 2), got {tuple(sizes.shape)}")
    return (sizes - 1.0) / 2.0


def _homogeneous(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 4, 4) kornia intrinsics ``[[K, 0], [0, 1]]`` and extrinsics ``[[R, t], [0, 1]]``,
    assembled with ``cat`` (no in-place writes, so gradients flow)."""
    b = K.shape[0]
    col = torch.zeros(b, 3, 1, dtype=K.dtype, device=K.device)
    bottom = torch.cat([torch.zeros(b, 1, 3, dtype=K.dtype, device=K.device),
                        torch.ones(b, 1, 1, dtype=K.dtype, device=K.device)], -1)
    intr = torch.cat([torch.cat([K, col], -1), bottom], -2)
    extr = torch.cat([torch.cat([R, t[:, :, None]], -1), bottom.to(R.dtype)], -2)
    return intr, extr


def _kornia_pinhole(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, sizes: torch.Tensor):
    """kornia ``PinholeCamera`` from K (B, 3, 3), R (B, 3, 3), t (B, 3), sizes (B, 2)."""
    from kornia.geometry.camera import PinholeCamera

    intr, extr = _homogeneous(K, R, t)
    return PinholeCamera(intr, extr, sizes[:, 1].to(K.dtype), sizes[:, 0].to(K.dtype))


def kornia_camera(focal: torch.Tensor, principal: torch.Tensor, R: torch.Tensor,
                  t: torch.Tensor, sizes: torch.Tensor):
    """A batched kornia ``PinholeCamera`` from tensors, differentiably.

    Args:
        focal: (B,) px. principal: (B, 2) px. R: (B, 3, 3). t: (B, 3) mm.
        sizes: (B, 2) (width, height).

    kornia's convention is this one (it multiplies by K and the 4×4 ``cam_from_world``
    extrinsics; y down, +z forward), so ``kornia_camera(...).project(X)`` equals
    :func:`project_points` with ``K = intrinsics(focal, principal)``. The 4×4 matrices are
    assembled with ``torch.stack``/``cat`` (no in-place writes into a leaf), so gradients
    reach ``focal``, ``R`` and ``t`` through kornia's ``PinholeCamera.project`` (checked by
    ``gradcheck`` in ``tests/camera``).
    """
    if focal.ndim != 1:
        raise ShapeMismatchError(f"focal: expected shape (B,), got {tuple(focal.shape)}")
    return _kornia_pinhole(intrinsics(focal, principal), R, t, sizes)


def distance_to_fit(radius_mm: float, focal_px: float, size_px: float, fill: float = 0.9) -> float:
    """Distance (mm) at which a sphere of ``radius_mm`` spans ``fill`` of ``size_px``.

    A centred sphere at distance ``d`` projects to a disc of radius
    ``f r / sqrt(d² - r²)`` pixels; solving for ``fill · size / 2`` gives
    ``d = r sqrt(1 + (f / p)²)`` with ``p = fill · size / 2``.
    """
    if not (radius_mm > 0 and focal_px > 0 and size_px > 0 and 0 < fill <= 1):
        raise InvalidInputError(
            f"distance_to_fit: expected positive radius, focal, size and fill in (0, 1], "
            f"got {radius_mm}, {focal_px}, {size_px}, {fill}"
        )
    p = fill * size_px / 2.0
    return float(radius_mm * math.sqrt(1.0 + (focal_px / p) ** 2))
