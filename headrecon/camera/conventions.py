"""The camera value of headrecon and its conversions to other conventions.

:class:`Camera` is an immutable numpy value in the OpenCV convention of
:mod:`headrecon.camera`; it converts to and from kornia's ``PinholeCamera``
(:meth:`Camera.to_kornia`, :meth:`Camera.from_kornia`), to pyrender/OpenGL
(:meth:`Camera.to_pyrender`, :data:`OPENCV_FROM_OPENGL`) and to JSON
(:meth:`Camera.to_dict`, :meth:`Camera.from_dict`). kornia and pyrender are imported only
inside the methods that need them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from .._validate import as_array
from ..errors import InvalidInputError, ShapeMismatchError
from .pinhole import (
    Projection,
    _kornia_pinhole,
    image_center,
    project_points,
    transform_points,
    unproject_points,
)
from .rotations import axis_angle_to_matrix, look_at_rotation

__all__ = ["Camera", "OPENCV_FROM_OPENGL"]

# Flips camera y and z: OpenGL (x right, y up, looking down -z) <-> OpenCV (y down, +z).
OPENCV_FROM_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera (no distortion) in the OpenCV convention.

    Attributes:
        K: (3, 3) float64 intrinsics, pixels.
        R: (3, 3) float64 cam_from_world rotation (proper: det = +1).
        t: (3,) float64 cam_from_world translation, mm.
        width, height: image size, pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = as_array(self.K, "K", shape=(3, 3))
        R = as_array(self.R, "R", shape=(3, 3))
        t = as_array(self.t, "t", shape=(3,))
        if not (K[2, 0] == 0 and K[2, 1] == 0 and K[1, 0] == 0 and K[2, 2] == 1):
            raise InvalidInputError(
                f"K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
            )
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InvalidInputError(f"K: expected positive focal lengths, got {K[0, 0]}, {K[1, 1]}")
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise InvalidInputError(
                f"R: expected a proper rotation (R R^T = I within 1e-6, det +1), "
                f"got orthogonality error {err:.2g}, det {np.linalg.det(R):.3f}"
            )
        w, h = int(self.width), int(self.height)
        if w != self.width or h != self.height or w <= 0 or h <= 0:
            raise InvalidInputError(
                f"width, height: expected positive integers, got {self.width}, {self.height}"
            )
        for name, arr in (("K", K), ("R", R), ("t", t)):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def intrinsics(
        focal_px: float | tuple[float, float], width: int, height: int,
        principal_point: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """``K`` for a focal length and an image size; the principal point defaults to the
        image centre ``((W - 1) / 2, (H - 1) / 2)`` (pixel-centre convention)."""
        fx, fy = (focal_px, focal_px) if np.isscalar(focal_px) else focal_px
        cx, cy = image_center(np.array([width, height])) if principal_point is None \
            else principal_point
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @classmethod
    def from_fov(
        cls,
        fov_y_deg: float,
        width: int,
        height: int,
        *,
        R: np.ndarray | None = None,
        t: np.ndarray | None = None,
    ) -> Camera:
        """Square pixels with vertical field of view ``fov_y_deg`` (edge to edge of the
        image, i.e. over ``height`` pixels); pose defaults to identity."""
        if not 0 < fov_y_deg < 180:
            raise InvalidInputError(f"fov_y_deg: expected (0, 180), got {fov_y_deg}")
        f = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
        return cls(
            cls.intrinsics(f, width, height),
            np.eye(3) if R is None else R,
            np.zeros(3) if t is None else t,
            width,
            height,
        )

    @classmethod
    def look_at(
        cls,
        eye: Sequence[float],
        target: Sequence[float],
        up: Sequence[float] = (0.0, 1.0, 0.0),
        *,
        focal_px: float,
        width: int,
        height: int,
        principal_point: tuple[float, float] | None = None,
    ) -> Camera:
        """A camera at ``eye`` (world, mm) looking at ``target``, image-up towards ``up``."""
        eye_a = as_array(eye, "eye", shape=(3,))
        target_a = as_array(target, "target", shape=(3,))
        up_a = as_array(up, "up", shape=(3,))
        if np.linalg.norm(target_a - eye_a) == 0:
            raise InvalidInputError("eye, target: expected distinct points")
        R = look_at_rotation(eye_a, target_a, up_a)
        return cls(
            cls.intrinsics(focal_px, width, height, principal_point), R, -R @ eye_a, width, height
        )

    @classmethod
    def orbit(
        cls,
        yaw_deg: float,
        pitch_deg: float,
        distance_mm: float,
        target: Sequence[float] = (0.0, 0.0, 0.0),
        focal_px: float = 1000.0,
        width: int = 640,
        height: int = 480,
        *,
        up: Sequence[float] = (0.0, 1.0, 0.0),
        forward: Sequence[float] = (0.0, 0.0, 1.0),
    ) -> Camera:
        """A camera on a sphere around ``target``, seeing the subject as if its head were
        turned by ``yaw_deg`` about its vertical axis, then tilted by ``pitch_deg``.

        The subject's frame is given by ``up`` (its vertical) and ``forward`` (where its
        face points); by default the model frame of ``docs/conventions.md``. At yaw =
        pitch = 0 the camera looks at the face from ``target + distance · forward``.
        Positive yaw: the head turns to the subject's left (right-handed about ``up``), so
        the camera sees the subject's right side. Positive pitch: the head tilts down
        (right-handed about ``left = up × forward``), so the camera sees the crown.
        Equivalently the camera moves by the inverse rotation: its centre is
        ``target + d · R_up(-yaw) R_left(-pitch) forward`` (elevation = pitch, azimuth =
        -yaw).
        """
        up_a = as_array(up, "up", shape=(3,))
        fwd = as_array(forward, "forward", shape=(3,))
        up_a = up_a / np.linalg.norm(up_a)
        fwd = fwd - up_a * (fwd @ up_a)
        if np.linalg.norm(fwd) < 1e-9:
            raise InvalidInputError("forward: expected a direction not parallel to up")
        fwd = fwd / np.linalg.norm(fwd)
        left = np.cross(up_a, fwd)
        if not distance_mm > 0:
            raise InvalidInputError(f"distance_mm: expected > 0, got {distance_mm}")
        yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
        # Head rotation H = R_left(pitch) R_up(yaw) (right-handed; yaw about the subject's
        # vertical first, then pitch about the horizontal axis, so the camera's elevation
        # is ``pitch`` at every yaw). Seeing H·X from camera C is seeing X from C·H: the
        # camera centre moves to H^-1 (eye - target) and its up vector to H^-1 up.
        rot_up = axis_angle_to_matrix(up_a * yaw)
        rot_left = axis_angle_to_matrix(left * pitch)
        head = rot_left @ rot_up
        inv = head.T
        eye = np.asarray(target, float) + distance_mm * (inv @ fwd)
        cam_up = inv @ up_a
        return cls.look_at(eye, target, cam_up, focal_px=focal_px, width=width, height=height)

    # ------------------------------------------------------------------ views
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return (self.width, self.height)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in the world, mm: ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def cam_from_world(self) -> np.ndarray:
        """(4, 4) rigid transform world -> camera."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R, self.t
        return m

    @property
    def world_from_cam(self) -> np.ndarray:
        """(4, 4) rigid transform camera -> world (the camera's pose)."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.R.T, self.center
        return m

    def with_pose(self, R: np.ndarray, t: np.ndarray) -> Camera:
        return replace(self, R=R, t=t)

    def scaled(self, factor: float) -> Camera:
        """The same view at ``factor`` × the resolution (integer size required).

        Pixel centres map as ``u' + 0.5 = factor (u + 0.5)``, so ``f' = factor f`` and
        ``c' = factor (c + 0.5) - 0.5``.
        """
        w, h = self.width * factor, self.height * factor
        if abs(w - round(w)) > 1e-9 or abs(h - round(h)) > 1e-9:
            raise InvalidInputError(f"factor: expected an integer image size, got {w} x {h}")
        K = self.K.copy()
        K[0, 0] *= factor
        K[0, 1] *= factor
        K[1, 1] *= factor
        K[0, 2] = factor * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = factor * (K[1, 2] + 0.5) - 0.5
        return replace(self, K=K, width=round(w), height=round(h))

    # ------------------------------------------------------------------ projection
    def project(self, points: Any) -> Projection:
        """Project world points ``(N, 3)`` or ``(B, N, 3)`` (numpy or torch, mm).

        Returns:
            :class:`Projection` of the same array type: ``pixels (..., N, 2)``,
            ``depth (..., N)`` (camera z, mm).
        """
        if isinstance(points, torch.Tensor):
            K = torch.tensor(self.K, dtype=points.dtype, device=points.device)
            R = torch.tensor(self.R, dtype=points.dtype, device=points.device)
            t = torch.tensor(self.t, dtype=points.dtype, device=points.device)
            return project_points(points, K, R, t)
        p = np.asarray(points, dtype=np.float64)
        if p.ndim not in (2, 3) or p.shape[-1] != 3:
            raise ShapeMismatchError(f"points: expected (N, 3) or (B, N, 3), got {p.shape}")
        return project_points(p, self.K, self.R, self.t)

    def to_camera_frame(self, points: np.ndarray) -> np.ndarray:
        """``R p + t`` for world points ``(..., 3)`` (mm) as float64 numpy."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim == 1:
            return transform_points(p[None], self.R, self.t)[0]
        return transform_points(p, self.R, self.t)

    def unproject(self, pixels: Any, depth: Any) -> np.ndarray:
        """World points ``(N, 3)`` (mm) seen at ``pixels (N, 2)`` with camera depth
        ``depth (N,)`` (mm): the inverse of :meth:`project` (numpy, float64)."""
        px = as_array(pixels, "pixels", shape=(None, 2))
        z = as_array(depth, "depth", shape=(len(px),))
        return unproject_points(px, z, self.K, self.R, self.t)

    def in_image(self, pixels: np.ndarray) -> np.ndarray:
        """(N,) bool: pixel coordinates inside ``[-0.5, W - 0.5) x [-0.5, H - 0.5)``."""
        p = np.asarray(pixels)
        return (
            (p[..., 0] >= -0.5) & (p[..., 0] < self.width - 0.5)
            & (p[..., 1] >= -0.5) & (p[..., 1] < self.height - 0.5)
        )

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        """JSON-friendly: ``K``, ``R``, ``t`` (mm), ``width``, ``height``, ``convention``."""
        return {
            "convention": "opencv",
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        if d.get("convention", "opencv") != "opencv":
            raise InvalidInputError(
                f"camera: expected convention 'opencv', got {d.get('convention')!r}"
            )
        try:
            return cls(np.array(d["K"]), np.array(d["R"]), np.array(d["t"]),
                       d["width"], d["height"])
        except KeyError as exc:
            raise InvalidInputError(f"camera: missing key {exc.args[0]!r}") from None

    # ------------------------------------------------------------------ conversions
    def to_kornia(self, batch_size: int = 1, dtype: torch.dtype = torch.float64,
                  device: str | torch.device = "cpu"):
        """A batched ``kornia.geometry.camera.PinholeCamera`` (same convention: kornia
        multiplies by K and the 4×4 cam_from_world extrinsics, y down, +z forward)."""
        b = int(batch_size)

        def batch(a: np.ndarray) -> torch.Tensor:
            x = torch.tensor(a, dtype=dtype, device=device)
            return x.expand(b, *x.shape).clone()

        return _kornia_pinhole(batch(self.K), batch(self.R), batch(self.t),
                               batch(np.array(self.size, dtype=np.float64)))

    @classmethod
    def from_kornia(cls, pinhole, index: int = 0) -> Camera:
        """The ``index``-th camera of a kornia ``PinholeCamera`` batch."""
        intr = pinhole.intrinsics[index].detach().cpu().double().numpy()
        extr = pinhole.extrinsics[index].detach().cpu().double().numpy()
        w = float(pinhole.width[index])
        h = float(pinhole.height[index])
        K = intr[:3, :3].copy()
        return cls(K, extr[:3, :3], extr[:3, 3], round(w), round(h))

    def to_pyrender(self, znear: float, zfar: float):
        """``(pyrender.IntrinsicsCamera, pose (4, 4))`` drawing exactly what this camera sees.

        The pose is ``world_from_cam · diag(1, -1, -1, 1)`` (OpenGL looks down -z, +y up).
        OpenGL puts pixel centres at half-integers of window coordinates while OpenCV puts
        them at integers, so the principal point passed to pyrender is ``(cx + 0.5,
        cy + 0.5)``: verified by the marker render test (``tests/render``). Skew is not
        representable and raises.
        """
        from .._opengl import import_pyrender  # picks the GL platform before pyrender loads

        pyrender = import_pyrender()
        if self.K[0, 1] != 0:
            raise InvalidInputError("K: pyrender cannot represent a skewed camera (K[0,1] != 0)")
        if not 0 < znear < zfar:
            raise InvalidInputError(f"znear, zfar: expected 0 < znear < zfar, got {znear}, {zfar}")
        cam = pyrender.IntrinsicsCamera(
            fx=self.fx, fy=self.fy, cx=self.cx + 0.5, cy=self.cy + 0.5, znear=znear, zfar=zfar
        )
        return cam, self.world_from_cam @ OPENCV_FROM_OPENGL
