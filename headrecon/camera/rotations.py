"""Rotations: axis angle (Rodrigues), unit quaternions, Tait-Bryan angles, look-at.

Pure torch functions, batched over leading dimensions and differentiable (every formula
that would have a NaN gradient somewhere says how it avoids it). Each also accepts numpy
arrays (numpy in, float64 numpy out). Conversions are named ``x_to_y``; rotation matrices
act on column vectors (``p' = R @ p``).
"""

from __future__ import annotations

import torch

from ..errors import InvalidInputError, ShapeMismatchError
from ._dispatch import dispatch

__all__ = [
    "skew",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "euler_to_matrix",
    "matrix_to_euler",
    "look_at_rotation",
]


@dispatch
def skew(w: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices ``[w]_x (..., 3, 3)`` of vectors ``w (..., 3)``:
    ``[w]_x @ v = w × v``."""
    if w.shape[-1:] != (3,):
        raise ShapeMismatchError(f"w: expected shape (..., 3), got {tuple(w.shape)}")
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [
            torch.stack([z, -w[..., 2], w[..., 1]], -1),
            torch.stack([w[..., 2], z, -w[..., 0]], -1),
            torch.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


@dispatch
def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: rotation vectors ``(..., 3)`` (radians) to matrices ``(..., 3, 3)``.

    ``R = I + sin(θ)/θ [w]_x + (1 - cos θ)/θ² [w]_x²`` with ``θ = |w|``; the same as
    ``cv2.Rodrigues``. Accepts torch tensors or numpy arrays (numpy in, numpy out).
    """
    w = axis_angle
    if w.shape[-1:] != (3,):
        raise ShapeMismatchError(f"axis_angle: expected shape (..., 3), got {tuple(w.shape)}")
    theta2 = (w * w).sum(-1)
    small = theta2 < 1e-8
    # NaN-safe: |w| has an undefined gradient at 0, so take the root of a value that is
    # kept away from 0 and use the Taylor series (sin θ/θ ≈ 1 - θ²/6, (1 - cos θ)/θ² ≈
    # 1/2 - θ²/24) where θ is tiny; torch.where then never sees a NaN in either branch.
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    k = skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


@dispatch
def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` to rotation vectors ``(..., 3)`` (radians, |w| ≤ π).

    Goes through the unit quaternion (Shepperd's branch choice), which is accurate near
    θ = 0 and θ = π where the trace formula ``acos((tr R - 1)/2)`` is not.
    """
    q = _matrix_to_quaternion(matrix)  # (..., 4) as (w, x, y, z), w >= 0
    v = q[..., 1:]
    s2 = (v * v).sum(-1)
    small = s2 < 1e-12
    # NaN-safe: sqrt at 0 has an infinite gradient; use a safe argument and the series
    # 2·atan2(s, w)/s ≈ 2/w (w ≈ 1 there) for tiny rotations.
    s = torch.sqrt(torch.where(small, torch.ones_like(s2), s2))
    angle_over_s = torch.where(small, 2.0 / q[..., 0], 2.0 * torch.atan2(s, q[..., 0]) / s)
    return v * angle_over_s[..., None]


@dispatch
def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` as ``(w, x, y, z)``
    with ``w ≥ 0`` (Shepperd 1978: divide by the largest of the four ``4 q_i²``)."""
    return _matrix_to_quaternion(matrix)


@dispatch
def quaternion_to_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """Quaternions ``(..., 4)`` as ``(w, x, y, z)`` to rotation matrices ``(..., 3, 3)``.

    The quaternion is normalised first (``q`` and ``c q`` for ``c ≠ 0`` give the same
    rotation); a zero quaternion raises.
    """
    q = quaternion
    if q.shape[-1:] != (4,):
        raise ShapeMismatchError(f"quaternion: expected shape (..., 4), got {tuple(q.shape)}")
    n2 = (q * q).sum(-1, keepdim=True)
    if bool((n2 == 0).any()):
        raise InvalidInputError("quaternion: expected non-zero quaternions, got a zero one")
    w, x, y, z = (q / torch.sqrt(n2)).unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _matrix_to_quaternion(m: torch.Tensor) -> torch.Tensor:
    if m.shape[-2:] != (3, 3):
        raise ShapeMismatchError(f"matrix: expected shape (..., 3, 3), got {tuple(m.shape)}")
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 q_i^2 for each component; the largest gives a well-conditioned division.
    cand = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        -1,
    )
    # NaN-safe: clamp before sqrt (rounding can make a candidate slightly negative) and
    # keep it positive so the gradient of sqrt stays finite.
    r = torch.sqrt(cand.clamp(min=1e-12))
    q0 = torch.stack(
        [r[..., 0] ** 2, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
         m[..., 1, 0] - m[..., 0, 1]], -1) / (2 * r[..., 0:1])
    q1 = torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], r[..., 1] ** 2, m[..., 1, 0] + m[..., 0, 1],
         m[..., 0, 2] + m[..., 2, 0]], -1) / (2 * r[..., 1:2])
    q2 = torch.stack(
        [m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], r[..., 2] ** 2,
         m[..., 2, 1] + m[..., 1, 2]], -1) / (2 * r[..., 2:3])
    q3 = torch.stack(
        [m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2],
         r[..., 3] ** 2], -1) / (2 * r[..., 3:4])
    all_q = torch.stack([q0, q1, q2, q3], -2)  # (..., 4 candidates, 4)
    best = cand.argmax(-1)
    q = torch.gather(all_q, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


_AXES = {"x": 0, "y": 1, "z": 2}


def _axis_rotation(axis: int, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def _check_order(order: str) -> tuple[int, int, int]:
    order = order.lower()
    if len(order) != 3 or set(order) - set("xyz") or len(set(order)) != 3:
        raise InvalidInputError(
            f"order: expected a permutation of 'xyz' (Tait-Bryan angles), got {order!r}"
        )
    return _AXES[order[0]], _AXES[order[1]], _AXES[order[2]]


@dispatch
def euler_to_matrix(angles: torch.Tensor, order: str = "yxz") -> torch.Tensor:
    """Tait-Bryan angles ``(..., 3)`` (radians) to matrices: ``R = R_a(θ0) R_b(θ1) R_c(θ2)``.

    ``order = "abc"`` names the axes of the three factors, left to right; this is the
    *intrinsic* sequence a, b, c (scipy ``Rotation.from_euler("ABC", ...)``, upper case).
    The default ``"yxz"`` is (yaw, pitch, roll) for a y-up frame.
    """
    i, j, k = _check_order(order)
    if angles.shape[-1:] != (3,):
        raise ShapeMismatchError(f"angles: expected shape (..., 3), got {tuple(angles.shape)}")
    return (
        _axis_rotation(i, angles[..., 0])
        @ _axis_rotation(j, angles[..., 1])
        @ _axis_rotation(k, angles[..., 2])
    )


@dispatch
def matrix_to_euler(matrix: torch.Tensor, order: str = "yxz") -> torch.Tensor:
    """Inverse of :func:`euler_to_matrix`: ``(..., 3, 3)`` to angles ``(..., 3)`` in radians.

    The middle angle lies in [-π/2, π/2]. At gimbal lock (middle angle ±π/2) the split
    between the first and last angle is not unique.
    """
    i, j, k = _check_order(order)
    if matrix.shape[-2:] != (3, 3):
        raise ShapeMismatchError(f"matrix: expected shape (..., 3, 3), got {tuple(matrix.shape)}")
    # parity of the permutation (i, j, k): +1 for cyclic orders (xyz, yzx, zxy)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    m = matrix
    # For R = R_i(a) R_j(b) R_k(c): R[i,k] = sign·sin b, R[j,k] = -sign·sin a cos b,
    # R[k,k] = cos a cos b, R[i,j] = -sign·cos b sin c, R[i,i] = cos b cos c.
    # atan2 of (sin b, cos b) rather than asin(R[i,k]): asin's gradient is infinite at
    # ±1, and hypot(R[i,i], R[i,j]) = |cos b| is exact where asin loses digits.
    cos_b = torch.sqrt((m[..., i, i] ** 2 + m[..., i, j] ** 2).clamp(min=1e-30))
    b = torch.atan2(sign * m[..., i, k], cos_b)
    a = torch.atan2(-sign * m[..., j, k], m[..., k, k])
    c = torch.atan2(-sign * m[..., i, j], m[..., i, i])
    return torch.stack([a, b, c], -1)


@dispatch
def look_at_rotation(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """``cam_from_world`` rotation ``(..., 3, 3)`` of a camera at ``eye`` looking at ``target``.

    The camera's +z points from ``eye`` to ``target``; its -y (image up) is as close to
    ``up`` as possible. Rows of the result are the camera axes in world coordinates.
    """
    z = target - eye
    z = z / z.norm(dim=-1, keepdim=True)
    x = torch.linalg.cross(-up, z, dim=-1)  # right = down × forward (x = y × z)
    nx = x.norm(dim=-1, keepdim=True)
    if bool((nx < 1e-9).any()):
        raise InvalidInputError("up: expected a direction not parallel to the viewing direction")
    x = x / nx
    y = torch.linalg.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -2)
