"""The one camera convention of headrecon, and everything that converts to and from it.

Convention (OpenCV; ``docs/conventions.md``, section "Cameras"):

- camera frame: +x right, +y down, +z forward (the viewing direction); millimetres;
- pixels: ``u`` to the right, ``v`` down; pixel ``(0, 0)`` is the **centre** of the
  top-left pixel, so an image of width ``W`` spans ``u`` in ``[-0.5, W - 0.5]``;
- ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels;
- extrinsics are ``cam_from_world``: ``X_cam = R @ X_world + t``; the camera centre in the
  world is ``-R.T @ t``;
- projection: ``[u, v, 1]^T ~ K (R X + t)``, depth is ``z_cam``.

:class:`Camera` is an immutable numpy value. The pure torch functions
(:func:`project_points`, :func:`axis_angle_to_matrix`, ...) are what differentiable code
(fitting) uses; they broadcast over leading batch dimensions. Conversions to kornia's
``PinholeCamera`` and to pyrender live here too (:meth:`Camera.to_kornia`,
:meth:`Camera.to_pyrender`, :func:`kornia_camera`); kornia, pyrender and OpenCV are
imported only inside the functions that need them.

The subject-relative orbit (:meth:`Camera.orbit`) assumes the model frame of
``docs/conventions.md``: +x towards the subject's left, +y up, +z out of the face.
**Positive yaw turns the head to the subject's left** (a right-handed rotation about +y):
the nose points towards the image's right and the subject's right cheek and right ear,
on the image's left, turn towards the camera. **Positive pitch tilts the head down**
(right-handed about +x, the subject's left): the camera sees more of the top of the head.

Modules:

- :mod:`.rotations` — axis angle (Rodrigues), quaternions, Tait-Bryan angles, look-at,
  the cross-product matrix;
- :mod:`.pinhole` — intrinsics, the projection and its inverse, the kornia camera;
- :mod:`.conventions` — the :class:`Camera` value and its conversions (kornia, pyrender,
  JSON), the subject-relative orbit;
- :mod:`.pnp` — camera pose from 2D-3D correspondences.
"""

from .conventions import OPENCV_FROM_OPENGL, Camera
from .pinhole import (
    Projection,
    distance_to_fit,
    image_center,
    intrinsics,
    kornia_camera,
    project_points,
    transform_points,
    unproject_points,
)
from .pnp import PnPResult, solve_pnp
from .rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    look_at_rotation,
    matrix_to_axis_angle,
    matrix_to_euler,
    matrix_to_quaternion,
    quaternion_to_matrix,
    skew,
)

__all__ = [
    "Camera",
    "Projection",
    "PnPResult",
    "project_points",
    "transform_points",
    "unproject_points",
    "intrinsics",
    "image_center",
    "kornia_camera",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "euler_to_matrix",
    "matrix_to_euler",
    "look_at_rotation",
    "skew",
    "solve_pnp",
    "distance_to_fit",
    "OPENCV_FROM_OPENGL",
]
