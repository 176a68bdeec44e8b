"""Round trips of every conversion of the Camera value: kornia, pyrender, JSON."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from headrecon.camera import OPENCV_FROM_OPENGL, Camera
from headrecon.errors import DependencyError


def _camera() -> Camera:
    cam = Camera.orbit(-31.0, 12.0, 700.0, target=(2.0, 15.0, -4.0), focal_px=1000.0)
    K = np.array([[1000.0, 0.0, 301.2], [0.0, 1021.0, 250.7], [0.0, 0.0, 1.0]])
    return Camera(K, cam.R, cam.t, 640, 480)


def test_kornia_round_trip_float32_on_the_batch():
    cam = _camera()
    kc = cam.to_kornia(batch_size=2, dtype=torch.float32)
    assert kc.intrinsics.dtype == torch.float32 and kc.batch_size == 2
    back = Camera.from_kornia(kc, index=1)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-7)
    np.testing.assert_allclose(back.R, cam.R, atol=1e-7)
    np.testing.assert_allclose(back.t, cam.t, rtol=1e-7)
    assert back.size == cam.size


def test_pyrender_round_trip():
    cam = _camera()
    try:
        pc, pose = cam.to_pyrender(10.0, 5000.0)
    except DependencyError as exc:  # pyrender or every GL platform missing
        pytest.skip(str(exc))
    # back to OpenCV: the pose is world_from_cam with y and z flipped (an involution)
    np.testing.assert_allclose(pose @ OPENCV_FROM_OPENGL, cam.world_from_cam, atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(pose @ OPENCV_FROM_OPENGL), cam.cam_from_world,
                               atol=1e-9)
    K = Camera.intrinsics((pc.fx, pc.fy), cam.width, cam.height,
                          (pc.cx - 0.5, pc.cy - 0.5))
    np.testing.assert_allclose(K, cam.K, atol=1e-12)


def test_dict_round_trip_is_exact_through_json():
    import json

    cam = _camera()
    back = Camera.from_dict(json.loads(json.dumps(cam.to_dict())))
    for a, b in ((back.K, cam.K), (back.R, cam.R), (back.t, cam.t)):
        np.testing.assert_array_equal(a, b)
    assert back.size == cam.size


def test_camera_frame_round_trip(rng):
    cam = _camera()
    p = rng.standard_normal((7, 3)) * 80
    pc = cam.to_camera_frame(p)
    np.testing.assert_allclose((pc - cam.t) @ cam.R, p, atol=1e-10)
    np.testing.assert_allclose(cam.to_camera_frame(p[0]), pc[0], atol=1e-12)
    np.testing.assert_allclose(cam.to_camera_frame(cam.center), 0.0, atol=1e-9)
