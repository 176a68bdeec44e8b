"""Anchors, decoding, weighted NMS and the MediaPipe-exact crop, on synthetic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from headrecon.landmarks2d.crop import RotatedRect, crop_to_tensor, warp_bilinear_u8
from headrecon.landmarks2d.detector import decode_detections, ssd_anchors, weighted_nms
from headrecon.landmarks2d.landmarker import roi_from_detection


def test_anchors_layout():
    a = ssd_anchors(128, (8, 16, 16, 16), 0.5)
    assert a.shape == (896, 2)
    # 16x16 grid, 2 anchors per cell, row-major; then 8x8 grid, 6 per cell.
    np.testing.assert_allclose(a[0], a[1])
    np.testing.assert_allclose(a[0], [0.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[2], [1.5 / 16, 0.5 / 16])
    np.testing.assert_allclose(a[32], [0.5 / 16, 1.5 / 16])
    np.testing.assert_allclose(a[512:518], np.tile([0.5 / 8, 0.5 / 8], (6, 1)))
    np.testing.assert_allclose(a[-1], [7.5 / 8, 7.5 / 8])


def test_decode_recovers_a_constructed_box():
    anchors = ssd_anchors()
    raw = np.zeros((896, 16))
    logits = np.full(896, -10.0)
    k = 600
    cx, cy, w, h = 0.40, 0.55, 0.30, 0.35  # the box we encode, in [0, 1]
    kps = np.array([[0.33, 0.5], [0.47, 0.5], [0.4, 0.58], [0.4, 0.65], [0.27, 0.52],
                    [0.53, 0.52]])
    raw[k, :4] = [(cx - anchors[k, 0]) * 128, (cy - anchors[k, 1]) * 128, w * 128, h * 128]
    raw[k, 4:] = ((kps - anchors[k]) * 128).ravel()
    logits[k] = 2.0
    boxes, kp, scores = decode_detections(raw, logits, anchors, 128, 0.5)
    assert boxes.shape == (1, 4)
    np.testing.assert_allclose(boxes[0], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    np.testing.assert_allclose(kp[0], kps)
    np.testing.assert_allclose(scores, [1 / (1 + math.exp(-2.0))])


def test_weighted_nms_blends_overlaps_and_keeps_separate_faces():
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [0.1, 0.0, 1.1, 1.0], [3.0, 3.0, 4.0, 4.0]])
    kps = np.array([[[0.5, 0.5]], [[0.6, 0.5]], [[3.5, 3.5]]])
    scores = np.array([0.9, 0.6, 0.8])
    b, k, s = weighted_nms(boxes, kps, scores, 0.3)
    assert len(b) == 2
    np.testing.assert_allclose(s, [0.9, 0.8])  # the best score survives, in score order
    wsum = 0.9 + 0.6
    np.testing.assert_allclose(b[0], (0.9 * boxes[0] + 0.6 * boxes[1]) / wsum)
    np.testing.assert_allclose(k[0], (0.9 * kps[0] + 0.6 * kps[1]) / wsum)
    np.testing.assert_allclose(b[1], boxes[2])
    b0, k0, s0 = weighted_nms(np.zeros((0, 4)), np.zeros((0, 1, 2)), np.zeros(0), 0.3)
    assert len(b0) == len(k0) == len(s0) == 0


def test_fixed_point_warp_is_the_formula_bit_for_bit(rng):
    """The warp (cv::remap with fixed-point maps) against the same sum in numpy
    (``reference=True``), on random images and regions — rotated, mirrored, partly or
    wholly outside the image; and this OpenCV passes the one-off check that picks remap."""
    import cv2

    from headrecon.landmarks2d.crop import _remap_is_fixed_point

    assert _remap_is_fixed_point()

    for t in range(40):
        hh, ww_ = rng.integers(30, 400, 2)
        img = rng.integers(0, 256, (hh, ww_, 3), dtype=np.uint8)
        side = rng.uniform(10, 1.5 * max(hh, ww_))
        rect = RotatedRect((rng.uniform(-0.3, 1.3) * ww_, rng.uniform(-0.3, 1.3) * hh),
                           (side, side), rng.uniform(-np.pi, np.pi))
        n = int(rng.choice([48, 128, 192]))
        dst = np.array([[0, n], [0, 0], [n, 0], [n, n]], np.float32)
        if t % 2:
            dst = dst[[3, 2, 1, 0]]
        m = cv2.getPerspectiveTransform(rect.corners(), dst)
        for border in ("zero", "replicate"):
            np.testing.assert_array_equal(
                warp_bilinear_u8(img, m, (n, n), border),
                warp_bilinear_u8(img, m, (n, n), border, reference=True))


@pytest.mark.parametrize("border", ["zero", "replicate"])
def test_fixed_point_warp_agrees_with_opencv_to_one_grey_level(border, rng):
    import cv2

    # A smooth image (gradients <= ~12 grey levels per px): coordinate rounding to 1/32 px
    # then changes values by < 0.4 levels, so only the final rounding differs.
    yy, xx = np.mgrid[0:60, 0:80]
    phase = rng.uniform(0, 2 * np.pi, size=3)
    img = np.stack([127.5 + 120 * np.sin(0.1 * xx + 0.07 * yy + p) for p in phase], axis=-1)
    img = np.rint(img).astype(np.uint8)
    # inside the image (the border blends towards 0 with a steep edge, where 1/32-px
    # rounding shows more)
    rect = RotatedRect((40.3, 29.6), (38.0, 38.0), 0.4)
    dst = np.array([[0, 48], [0, 0], [48, 0], [48, 48]], np.float32)
    m = cv2.getPerspectiveTransform(rect.corners(), dst)
    ours = warp_bilinear_u8(img, m, (48, 48), border).astype(int)
    mode = cv2.BORDER_CONSTANT if border == "zero" else cv2.BORDER_REPLICATE
    ref = cv2.warpPerspective(img, m, (48, 48), flags=cv2.INTER_LINEAR,
                              borderMode=mode).astype(int)
    # OpenCV >= 4.11 interpolates in float; 4.x (and this) in 1/32-px fixed point: on a
    # smooth image the two differ by rounding only (at most one level).
    assert np.abs(ours - ref).max() <= 1
    # An integer translation is an exact copy.
    shift = np.array([[1, 0, -5], [0, 1, -7], [0, 0, 1]], np.float64)
    np.testing.assert_array_equal(warp_bilinear_u8(img, shift, (20, 10), border),
                                  img[7:17, 5:25])
    # Shifted outwards by (3, 2) px: the first rows/columns come from the border rule.
    out = warp_bilinear_u8(img, np.array([[1, 0, 3], [0, 1, 2], [0, 0, 1.0]]), (10, 8), border)
    np.testing.assert_array_equal(out[2:, 3:], img[:6, :7])
    want = 0 if border == "zero" else img[0, 0]
    np.testing.assert_array_equal(out[0, 0], np.broadcast_to(want, (3,)))


def test_crop_and_projection_are_inverse(rng):
    """A point drawn at a known image position shows up where to_image maps it back."""
    img = np.zeros((200, 300, 3), np.uint8)
    img[118:123, 168:173] = 255  # a bright 5x5 blob centred on (170, 120)
    rect = RotatedRect((150.0, 100.0), (120.0, 120.0), -0.5)
    t = crop_to_tensor(img, rect, (96, 96), (0.0, 1.0), "zero")[0, :, :, 0]
    ys, xs = np.nonzero(t > 0.5)
    uv = np.array([[xs.mean(), ys.mean()]])
    back = rect.to_image(uv, (96, 96))[0]
    # the blob's centroid in the 96/120-scaled tensor is within a tensor pixel: ~1.25 px.
    assert np.linalg.norm(back - [170, 120]) < 1.3


def test_roi_rotation_follows_the_eyes():
    from headrecon.landmarks2d.detector import FaceDetection

    kp = np.zeros((6, 2))
    kp[0], kp[1] = [100, 100], [200, 200]  # left eye 45 deg below the right eye on screen
    det = FaceDetection(np.array([50.0, 60.0, 250.0, 240.0]), kp, 0.9)
    roi = roi_from_detection(det, (400, 400), 1.5)
    assert roi.rotation == pytest.approx(math.pi / 4)
    assert roi.center == pytest.approx((150.0, 150.0))
    assert roi.size == pytest.approx((300.0, 300.0))  # longer side 200 x 1.5


def test_full_range_anchors_layout():
    # face_detection_full_range: 192 px, one stride-4 layer, one anchor per cell
    # (interpolated_scale_aspect_ratio 0) -> a 48x48 grid of 2304 anchors, row-major.
    from headrecon.landmarks2d.detector import DETECTOR_MODELS

    spec = DETECTOR_MODELS["full"]
    a = ssd_anchors(spec.input_size, spec.strides, 0.5, spec.anchors_per_layer)
    assert a.shape == (2304, 2) == (spec.num_anchors, 2)
    np.testing.assert_allclose(a[0], [0.5 / 48, 0.5 / 48])
    np.testing.assert_allclose(a[1], [1.5 / 48, 0.5 / 48])
    np.testing.assert_allclose(a[48], [0.5 / 48, 1.5 / 48])
    np.testing.assert_allclose(a[-1], [47.5 / 48, 47.5 / 48])
    short = DETECTOR_MODELS["short"]
    assert len(ssd_anchors(short.input_size, short.strides, 0.5,
                           short.anchors_per_layer)) == short.num_anchors


def test_full_range_decode_recovers_a_constructed_box():
    from headrecon.landmarks2d.detector import DETECTOR_MODELS

    spec = DETECTOR_MODELS["full"]
    n = spec.input_size
    anchors = ssd_anchors(n, spec.strides, 0.5, spec.anchors_per_layer)
    raw = np.zeros((2304, 16))
    logits = np.full(2304, -10.0)
    k = 48 * 30 + 17  # row 30, column 17: centre (17.5/48, 30.5/48)
    cx, cy, w, h = 0.37, 0.64, 0.12, 0.15
    kps = np.array([[0.34, 0.62], [0.40, 0.62], [0.37, 0.65], [0.37, 0.68], [0.31, 0.63],
                    [0.43, 0.63]])
    raw[k, :4] = [(cx - anchors[k, 0]) * n, (cy - anchors[k, 1]) * n, w * n, h * n]
    raw[k, 4:] = ((kps - anchors[k]) * n).ravel()
    logits[k] = 1.0  # sigmoid 0.731: above the full-range threshold 0.6
    logits[k + 1] = 0.2  # sigmoid 0.55: below it, dropped
    boxes, kp, scores = decode_detections(raw, logits, anchors, n, spec.min_score)
    assert boxes.shape == (1, 4)
    np.testing.assert_allclose(boxes[0], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    np.testing.assert_allclose(kp[0], kps)
    np.testing.assert_allclose(scores, [1 / (1 + math.exp(-1.0))])


def test_roi_from_points_frames_the_points_in_the_eye_frame():
    from headrecon.landmarks2d.landmarker import roi_from_points

    # points on a 100 x 60 box in a face frame, turned 30 deg on screen, centred at
    # (200, 150); points 33 and 263 on the box's horizontal midline
    rng = np.random.default_rng(0)
    q = np.column_stack([rng.uniform(-50, 50, 468), rng.uniform(-30, 30, 468)])
    q[:4] = [[-50, -30], [50, 30], [-50, 30], [50, -30]]
    q[33], q[263] = [-40, 0], [40, 0]
    a = math.radians(30)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    p = q @ rot.T + [200, 150]
    roi = roi_from_points(p, 1.5)
    assert roi.rotation == pytest.approx(a)
    assert roi.center == pytest.approx((200.0, 150.0))
    assert roi.size == pytest.approx((150.0, 150.0))  # longer side 100 x 1.5


def test_mesh_mirror_indices_pair_the_canonical_mesh_with_its_mirror_image():
    from headrecon.landmarks2d.maps import canonical_face_mesh, mesh_mirror_indices

    m = mesh_mirror_indices()
    v = canonical_face_mesh().vertices
    assert (m[m] == np.arange(468)).all()
    np.testing.assert_allclose(v[m] * [-1, 1, 1], v, atol=1e-6)
    assert m[33] == 263 and m[61] == 291 and m[1] == 1  # eye and mouth corners, nose tip


def test_points_key_names_what_decides_the_points():
    from headrecon.landmarks2d import LandmarkerConfig

    assert LandmarkerConfig().points_key == "mesh+second-pass+mirror"
    assert LandmarkerConfig(second_pass=False, mirror=False, threads=1).points_key == "mesh"
    assert LandmarkerConfig(model="attention", mirror=False).points_key == \
        "attention+second-pass"


def test_later_passes_refine_the_points_only_where_they_see_the_face(monkeypatch):
    """The first pass decides whether there is a face; the second and mirrored pass change
    the points only when their own presence reaches min_presence (a network stand-in
    returns points shifted by the pass number and the presence given)."""
    from headrecon.landmarks2d import FaceLandmarker
    from headrecon.landmarks2d.detector import FaceDetection

    rng = np.random.default_rng(1)
    base = np.column_stack([rng.uniform(40, 150, (468, 2)), np.zeros(468)])
    base[33, :2], base[263, :2] = [70, 90], [120, 90]

    def run(presences):
        calls = []

        def fake(self, tensor):
            calls.append(1)
            return base + [len(calls), 0, 0], None, presences[len(calls) - 1]

        monkeypatch.setattr(FaceLandmarker, "run_attention", fake)
        monkeypatch.setattr(FaceLandmarker, "preprocess",
                            lambda self, image, roi, mirror=False: np.zeros((1, 192, 192, 3)))
        kp = np.zeros((6, 2))
        kp[0], kp[1] = [80, 90], [120, 90]
        det = FaceDetection(np.array([50.0, 50.0, 150.0, 150.0]), kp, 0.9)
        out = FaceLandmarker("unused.onnx")(np.zeros((200, 200, 3), np.uint8), det)
        return out, len(calls)

    first, n = run([0.9, 0.2, 0.2])
    assert n == 3 and first.presence == 0.9
    second_only, _ = run([0.9, 0.9, 0.2])
    both, _ = run([0.9, 0.9, 0.9])
    absent, n_absent = run([0.2, 0.9, 0.9])
    assert n_absent == 1 and absent.presence == 0.2  # no face: no refinement runs
    d1 = first.points[:, :2] - second_only.points[:, :2]
    assert np.abs(d1).max() > 0.1  # the second pass was used
    assert np.abs(both.points - second_only.points).max() > 0.1  # and the mirrored one
    # refinements that lose the face leave the first pass's points, as no refinement does
    np.testing.assert_allclose(first.points, absent.points)
