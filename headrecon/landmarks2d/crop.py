"""Rotated crops of an image into a network input tensor, as MediaPipe's CPU path does.

MediaPipe's ``ImageToTensorCalculator`` (OpenCV converter) maps the four corners of a
rotated rectangle (``cv::RotatedRect``, angle in degrees, ``cv::boxPoints`` order
bottom-left, top-left, top-right, bottom-right) onto ``(0, h), (0, 0), (w, 0), (w, h)`` of
the output with ``cv::getPerspectiveTransform`` and samples with ``cv::warpPerspective``
(bilinear), then scales uint8 values linearly into the requested float range.

The sampling is re-implemented here (:func:`warp_bilinear_u8`) as OpenCV 4.x computes it,
the version MediaPipe is built with: source coordinates rounded to 1/32 px
(``INTER_BITS = 5``) and 15-bit fixed-point bilinear weights. OpenCV ≥ 4.11 computes the
same warp in floating point, which changes some output values by one grey level; the
detector is sensitive enough that this moves its box by most of a pixel. Matching the
integer arithmetic exactly is what makes our landmarks agree with MediaPipe's.

Coordinates are image pixels in OpenCV's convention (x right, y down, the centre of the
top-left pixel at (0, 0)); rotations are in radians, positive turning the rectangle
clockwise on screen (from +x towards +y).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["RotatedRect", "crop_to_tensor", "warp_bilinear_u8"]


@dataclass(frozen=True)
class RotatedRect:
    """A rectangle in image pixels.

    Attributes:
        center: (2,) float, px.
        size: (2,) float, (width, height) in px.
        rotation: radians, clockwise on screen.
    """

    center: tuple[float, float]
    size: tuple[float, float]
    rotation: float = 0.0

    def corners(self) -> np.ndarray:
        """(4, 2) float32 corners in ``cv::RotatedRect::points`` order (BL, TL, TR, BR).

        Computed in float32 as OpenCV does (centre, size and the angle in degrees are
        ``float`` there), so that the warp matrix is bit-for-bit MediaPipe's.
        """
        f = np.float32
        cx, cy = f(self.center[0]), f(self.center[1])
        w, h = f(self.size[0]), f(self.size[1])
        deg = f(f(f(self.rotation) * f(180.0)) / np.pi)  # MediaPipe: rotation * 180.f / M_PI
        rad = float(deg) * np.pi / 180.0
        b = f(f(np.cos(rad)) * f(0.5))
        a = f(f(np.sin(rad)) * f(0.5))
        p0 = (cx - a * h - b * w, cy + b * h - a * w)
        p1 = (cx + a * h - b * w, cy - b * h - a * w)
        p2 = (f(2) * cx - p0[0], f(2) * cy - p0[1])
        p3 = (f(2) * cx - p1[0], f(2) * cy - p1[1])
        return np.array([p0, p1, p2, p3], dtype=np.float32)

    def to_image(self, uv: np.ndarray, out_size: tuple[int, int]) -> np.ndarray:
        """Tensor coordinates ``(N, 2)`` (px of a ``(w, h)`` = ``out_size`` tensor) to image px.

        MediaPipe's ``LandmarkProjectionCalculator``: normalise by the tensor size, centre,
        rotate by ``rotation``, scale by the rectangle size, add its centre.
        """
        uv = np.asarray(uv, dtype=np.float64)
        x = uv[:, 0] / out_size[0] - 0.5
        y = uv[:, 1] / out_size[1] - 0.5
        c, s = np.cos(self.rotation), np.sin(self.rotation)
        return np.stack([(c * x - s * y) * self.size[0] + self.center[0],
                         (s * x + c * y) * self.size[1] + self.center[1]], axis=1)


def crop_to_tensor(
    image: np.ndarray,
    rect: RotatedRect,
    out_size: tuple[int, int],
    value_range: tuple[float, float],
    border: str,
    *,
    mirror: bool = False,
) -> np.ndarray:
    """Warp ``rect`` of ``image`` to a ``(1, h, w, 3)`` float32 tensor in ``value_range``.

    Args:
        image: (H, W, 3) uint8 RGB.
        rect: the region, image px.
        out_size: (w, h) of the tensor.
        value_range: (lo, hi): uint8 0 maps to lo and 255 to hi.
        border: "zero" (black outside the image) or "replicate" (edge pixels repeated).
        mirror: the region mirrored left-right (its left edge at the tensor's right): the
            crop of the mirrored image in the mirrored region, without mirroring the image
            (tensor x ``u`` is the unmirrored region's ``w - u``).
    """
    import cv2

    w, h = out_size
    dst = (np.array([[w, h], [w, 0], [0, 0], [0, h]], dtype=np.float32) if mirror
           else np.array([[0, h], [0, 0], [w, 0], [w, h]], dtype=np.float32))
    m = cv2.getPerspectiveTransform(rect.corners(), dst)
    warped = warp_bilinear_u8(image, m, out_size, border)
    lo, hi = value_range
    t = warped.astype(np.float32) * np.float32((hi - lo) / 255.0) + np.float32(lo)
    return t[None]


_TAB = 32  # INTER_TAB_SIZE = 1 << INTER_BITS
_COEF_BITS = 15  # INTER_REMAP_COEF_BITS


def warp_bilinear_u8(image: np.ndarray, dst_from_src: np.ndarray, out_size: tuple[int, int],
                     border: str, *, reference: bool = False) -> np.ndarray:
    """``cv::warpPerspective(..., INTER_LINEAR)`` of a uint8 image, as OpenCV 4.x computes it.

    For each output pixel (x, y) the source point is ``M⁻¹ (x, y, 1)``, scaled by 32 and
    rounded half to even; its integer part selects the 2×2 source block and its fraction
    (ax, ay) ∈ [0, 32)² the weights ``(32 - ax)(32 - ay)·32`` etc., which sum to 2¹⁵
    exactly; the weighted sum is rounded by ``(s + 2¹⁴) >> 15``. Outside samples are 0
    (``border="zero"``) or the nearest edge pixel (``"replicate"``).

    The source points are computed here (OpenCV 4.x's ``WarpPerspectiveInvoker``). The
    interpolation is ``cv::remap`` with those fixed-point maps (``CV_16SC2`` block corners,
    ``CV_16UC1`` fraction index ``32·ay + ax``), which OpenCV (4.x, and 5.1) computes with
    the 15-bit integer weights above, about 6× faster than the same sum in numpy; the
    numpy sum (``reference=True``) is used instead if a one-off check finds the installed
    OpenCV's remap different from it.

    Args:
        image: (H, W, C) uint8.
        dst_from_src: (3, 3) float, maps source px to output px (OpenCV's convention).
        out_size: (w, h) of the output.
        reference: compute the interpolation in numpy.
    Returns:
        (h, w, C) uint8.
    """
    if border not in ("zero", "replicate"):
        raise ValueError(f"border: expected 'zero' or 'replicate', got {border!r}")
    xi, yi = _source_points(dst_from_src, out_size)
    if not reference and _remap_is_fixed_point():
        return _interpolate_remap(image, xi, yi, border)
    return _interpolate_numpy(image, xi, yi, border)


def _source_points(dst_from_src: np.ndarray, out_size: tuple[int, int]):
    """(h, w) int64 source points of the output pixels, in 1/32 px (rounded half to even)."""
    w, h = out_size
    inv = np.linalg.inv(np.asarray(dst_from_src, dtype=np.float64))
    xs = np.arange(w, dtype=np.float64)[None, :]
    ys = np.arange(h, dtype=np.float64)[:, None]
    xw = inv[0, 0] * xs + (inv[0, 1] * ys + inv[0, 2])
    yw = inv[1, 0] * xs + (inv[1, 1] * ys + inv[1, 2])
    ww = inv[2, 0] * xs + (inv[2, 1] * ys + inv[2, 2])
    scale = np.where(ww != 0, _TAB / np.where(ww != 0, ww, 1.0), 0.0)
    lim = (-(2.0**31), 2.0**31 - 1)
    xi = np.rint(np.clip(xw * scale, *lim)).astype(np.int64)
    yi = np.rint(np.clip(yw * scale, *lim)).astype(np.int64)
    return xi, yi


def _interpolate_remap(image: np.ndarray, xi: np.ndarray, yi: np.ndarray,
                       border: str) -> np.ndarray:
    import cv2

    # block corners saturated to int16 as OpenCV does (such points are far outside)
    corners = np.stack([np.clip(xi >> 5, -32768, 32767), np.clip(yi >> 5, -32768, 32767)],
                       axis=-1).astype(np.int16)
    fraction = ((yi & (_TAB - 1)) * _TAB + (xi & (_TAB - 1))).astype(np.uint16)
    mode = cv2.BORDER_CONSTANT if border == "zero" else cv2.BORDER_REPLICATE
    out = cv2.remap(np.ascontiguousarray(image), corners, fraction, cv2.INTER_LINEAR,
                    borderMode=mode, borderValue=0)
    return out.reshape(*xi.shape, image.shape[2])


def _interpolate_numpy(image: np.ndarray, xi: np.ndarray, yi: np.ndarray,
                       border: str) -> np.ndarray:
    h, w = xi.shape
    xi, yi = xi.ravel(), yi.ravel()
    sx, sy = xi >> 5, yi >> 5
    ax, ay = (xi & (_TAB - 1)).astype(np.int32), (yi & (_TAB - 1)).astype(np.int32)
    weights = ((_TAB - ax) * (_TAB - ay) * _TAB, ax * (_TAB - ay) * _TAB,
               (_TAB - ax) * ay * _TAB, ax * ay * _TAB)
    hh, ww_ = image.shape[:2]
    flat = np.ascontiguousarray(image).reshape(hh * ww_, image.shape[2])
    acc = np.zeros((h * w, image.shape[2]), np.int32)
    for (dx, dy), wt in zip(((0, 0), (1, 0), (0, 1), (1, 1)), weights, strict=True):
        px, py = sx + dx, sy + dy
        idx = np.clip(py, 0, hh - 1) * ww_ + np.clip(px, 0, ww_ - 1)
        if border == "zero":
            wt = wt * ((px >= 0) & (px < ww_) & (py >= 0) & (py < hh))
        acc += flat[idx].astype(np.int32) * wt[:, None]
    out = (acc + (1 << (_COEF_BITS - 1))) >> _COEF_BITS
    return np.clip(out, 0, 255).astype(np.uint8).reshape(h, w, image.shape[2])


@functools.cache
def _remap_is_fixed_point() -> bool:
    """Whether the installed OpenCV's ``remap`` gives the numpy sum bit for bit (checked
    once per process on a random image, a rotated region half outside it, both borders)."""
    rng = np.random.default_rng(5)
    image = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
    c, s = np.cos(0.7), np.sin(0.7)
    m = np.array([[1.3 * c, -1.3 * s, 12.0], [1.3 * s, 1.3 * c, -20.0], [1e-4, 0.0, 1.0]])
    xi, yi = _source_points(m, (48, 48))
    ok = all(np.array_equal(_interpolate_remap(image, xi, yi, b),
                            _interpolate_numpy(image, xi, yi, b))
             for b in ("zero", "replicate"))
    if not ok:
        import logging

        logging.getLogger(__name__).warning(
            "this OpenCV's remap does not interpolate in OpenCV 4.x's fixed point; the face "
            "crops use the (slower) numpy sum")
    return ok
