"""The one projection: agrees with kornia's PinholeCamera and cv2.projectPoints, inverts,
builds intrinsics like Camera, and passes gradcheck through the kornia camera."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from kornia.geometry.camera import PinholeCamera

from headrecon.camera import (
    Camera,
    axis_angle_to_matrix,
    image_center,
    intrinsics,
    kornia_camera,
    project_points,
    transform_points,
    unproject_points,
)
from headrecon.errors import ShapeMismatchError


def _batch(dtype=torch.float64):
    """Two cameras (different focal, principal point, pose) and head-sized point sets."""
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 30, 3, generator=g, dtype=torch.float64) * 60
    focal = torch.tensor([900.0, 1400.0], dtype=torch.float64)
    pp = torch.tensor([[319.5, 239.5], [207.3, 161.9]], dtype=torch.float64)
    w = torch.tensor([[0.1, -0.4, 0.05], [-0.2, 0.9, 0.1]], dtype=torch.float64)
    t = torch.tensor([[4.0, -7.0, 650.0], [-12.0, 3.0, 820.0]], dtype=torch.float64)
    sizes = torch.tensor([[640.0, 480.0], [400.0, 320.0]], dtype=torch.float64)
    return [x.to(dtype) for x in (pts, focal, pp, axis_angle_to_matrix(w), t, sizes)]


def test_project_points_agrees_with_kornia_and_opencv():
    pts, focal, pp, R, t, sizes = _batch()
    K = intrinsics(focal, pp)
    pix, depth = project_points(pts, K, R, t)
    assert pix.shape == (2, 30, 2) and depth.shape == (2, 30)
    # kornia's own PinholeCamera built from plain 4x4 matrices (not through headrecon)
    intr = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    intr[:, :3, :3] = K
    extr = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    extr[:, :3, :3], extr[:, :3, 3] = R, t
    kc = PinholeCamera(intr, extr, sizes[:, 1], sizes[:, 0])
    torch.testing.assert_close(kc.project(pts), pix, rtol=0, atol=1e-9)
    torch.testing.assert_close(kornia_camera(focal, pp, R, t, sizes).project(pts), pix,
                               rtol=0, atol=1e-9)
    for b in range(2):
        rvec, _ = cv2.Rodrigues(R[b].numpy())
        cv_pix, _ = cv2.projectPoints(pts[b].numpy(), rvec, t[b].numpy(), K[b].numpy(),
                                      np.zeros(5))
        np.testing.assert_allclose(pix[b].numpy(), cv_pix[:, 0], atol=1e-8)
    torch.testing.assert_close(depth, transform_points(pts, R, t)[..., 2])


def test_project_points_float32_matches_float64():
    p64 = project_points(*_proj_args(torch.float64)).pixels
    p32 = project_points(*_proj_args(torch.float32)).pixels
    assert p32.dtype == torch.float32
    # float32 has ~7 digits; pixels of ~500 at depth ~700 mm: 1e-3 px
    torch.testing.assert_close(p32.double(), p64, rtol=0, atol=1e-3)


def _proj_args(dtype):
    pts, focal, pp, R, t, _ = _batch(dtype)
    return pts, intrinsics(focal, pp), R, t


def test_unproject_inverts_project(rng):
    pts, focal, pp, R, t, _ = _batch()
    K = intrinsics(focal, pp)
    pix, depth = project_points(pts, K, R, t)
    torch.testing.assert_close(unproject_points(pix, depth, K, R, t), pts, rtol=0, atol=1e-9)
    cam = Camera.orbit(20.0, -5.0, 700.0, focal_px=1200.0, width=320, height=240)
    p = rng.standard_normal((12, 3)) * 50
    pix, z = cam.project(p)
    np.testing.assert_allclose(cam.unproject(pix, z), p, atol=1e-9)
    with pytest.raises(ShapeMismatchError, match="pixels, depth"):
        unproject_points(pix, z[:3], cam.K, cam.R, cam.t)


def test_intrinsics_match_camera_intrinsics():
    K = intrinsics(np.array([1000.0, 750.0]), image_center(np.array([[640, 480], [33, 21]])))
    np.testing.assert_array_equal(K[0], Camera.intrinsics(1000.0, 640, 480))
    np.testing.assert_array_equal(K[1], Camera.intrinsics(750.0, 33, 21))
    with pytest.raises(ShapeMismatchError, match="focal, principal"):
        intrinsics(np.ones(2), np.ones((3, 2)))


def test_kornia_camera_gradcheck():
    pts, focal, pp, R, t, sizes = _batch()
    w = torch.tensor([[0.1, -0.4, 0.05], [-0.2, 0.9, 0.1]], dtype=torch.float64)
    args = [x[:, :4].clone() if x is pts else x.clone() for x in (focal, w, t, pts)]
    args = [a.requires_grad_(True) for a in args]

    def proj(f, w, t, X):
        return kornia_camera(f, pp, axis_angle_to_matrix(w), t, sizes).project(X)

    assert torch.autograd.gradcheck(proj, tuple(args), eps=1e-6, atol=1e-5)
