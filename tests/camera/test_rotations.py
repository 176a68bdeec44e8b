"""Rotation conversions: round trips, an independent oracle (scipy), gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from headrecon.camera import (
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
    skew,
)
from headrecon.errors import InvalidInputError, ShapeMismatchError


def _rotations(rng: np.random.Generator, n: int = 40) -> np.ndarray:
    """Random rotations plus the hard cases: identity, tiny, and near-π angles."""
    R = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    extra = Rotation.from_rotvec([[0, 0, 0], [1e-7, 0, 0], [np.pi - 1e-6, 0, 0],
                                  [0, np.pi * 0.999999, 0], [0, 0, np.pi]]).as_matrix()
    return np.concatenate([R, extra])


def test_quaternion_round_trip_and_matches_scipy(rng):
    R = _rotations(rng)
    q = matrix_to_quaternion(R)
    assert q.shape == (len(R), 4) and (q[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-12)
    # scipy stores (x, y, z, w); q and -q are the same rotation
    ref = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    same = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))
    assert same.max() < 1e-9


def test_quaternion_to_matrix_normalises_and_rejects_zero(rng):
    q = rng.standard_normal((5, 4))
    np.testing.assert_allclose(quaternion_to_matrix(3.0 * q), quaternion_to_matrix(q),
                               atol=1e-12)
    with pytest.raises(InvalidInputError, match="non-zero"):
        quaternion_to_matrix(np.zeros(4))
    with pytest.raises(ShapeMismatchError, match="quaternion"):
        quaternion_to_matrix(np.zeros(3))


def test_axis_angle_round_trip_batched_torch(dtype):
    g = torch.Generator().manual_seed(3)
    w = torch.randn(4, 6, 3, generator=g, dtype=torch.float64).to(dtype)
    R = axis_angle_to_matrix(w)
    assert R.shape == (4, 6, 3, 3) and R.dtype == dtype
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(axis_angle_to_matrix(matrix_to_axis_angle(R)), R,
                               rtol=0, atol=tol)


def test_skew_is_the_cross_product(rng):
    a, b = rng.standard_normal((2, 10, 3))
    np.testing.assert_allclose((skew(a) @ b[..., None])[..., 0], np.cross(a, b), atol=1e-12)
    with pytest.raises(ShapeMismatchError, match="w"):
        skew(np.zeros(2))


def test_quaternion_gradients():
    q = torch.tensor([[0.9, 0.1, -0.3, 0.2]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quaternion_to_matrix, (q,))
    w = torch.tensor([0.4, -0.1, 0.2], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda x: matrix_to_quaternion(axis_angle_to_matrix(x)), (w,))
